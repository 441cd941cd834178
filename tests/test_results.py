"""The terminal summary and the warnings a solution gets when the other checks would let it pass."""
from dataclasses import replace

import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.io import load_measurements, load_robot
from factorgraph_cal.results import fit_warnings, prior_sigma, summary
from factorgraph_cal.solve import calibrate

DATA = ROOT / "data" / "reelax8"


@pytest.fixture(scope="module")
def data():
    robot = load_robot(DATA / "robot.toml")
    return robot, load_measurements(DATA / "measurements.csv", robot.m)


@pytest.fixture(scope="module")
def self_wls(data):
    return calibrate(*data, method="wls", self_calibration=True)


@pytest.fixture(scope="module")
def odr(data):
    return calibrate(*data, method="odr")


def test_self_calibration_with_anchors_less_certain_than_their_prior_is_warned(self_wls):
    u = self_wls.nominal.uncertainty
    worse = [n for n, s in zip(self_wls.names, self_wls.sigmas) if s > prior_sigma(n, u)]
    assert worse and all(n.startswith("a") for n in worse)  # anchors up to ~115 mm against a 20 mm prior
    warning = next(w for w in self_wls.warnings if "worse by the data than by the prior" in w)
    assert warning.startswith(f"{len(worse)} parameters")
    prior = u.anchor
    worst = self_wls.names[int(np.argmax(self_wls.sigmas))]
    assert f"{worst} σ {self_wls.sigma(worst) * 1e3:.1f} mm (prior {prior * 1e3:.1f} mm)" in warning


def test_validation_worse_than_nominal_is_warned(self_wls):
    di = self_wls.displacement_initial
    worse = replace(self_wls, displacement_final=replace(di, orienting=di.orienting * 1.5), warnings=[])
    warnings = fit_warnings(worse)
    assert any(w.startswith("the validation orienting error is") and "makes orienting worse" in w for w in warnings)
    assert not any("positioning error is" in w for w in fit_warnings(self_wls))


def test_a_calibration_that_fits_gets_no_such_warning(odr):
    assert fit_warnings(odr) == [] and odr.warnings == []


def test_summary_columns_hold_four_digit_millimetres(odr):
    """σ of 1234.56 mm and 38.26 mm side by side stay separate numbers, under their headers."""
    C = odr.covariance.copy()
    j = odr.names.index("a2.y")
    C[j, j] = 1.23456**2
    text = summary(replace(odr, covariance=C))
    rows = [ln.split() for ln in text.splitlines() if ln.strip()[:1].isdigit() and len(ln.split()) == 9]
    assert len(rows) == odr.robot.m
    assert rows[1][5] == "1234.56"
    header = next(ln for ln in text.splitlines() if ln.strip().startswith("cable"))
    row = next(ln for ln in text.splitlines() if ln.strip().startswith("2 "))
    assert row.index("1234.56") + len("1234.56") == header.rindex(" y") + 2  # right-aligned under the σ column's y


def test_every_results_json_key_is_documented_in_the_readme(self_wls):
    import re

    from factorgraph_cal.results import to_json

    readme = (ROOT / "README.md").read_text()
    block = readme.split("### Output", 1)[1].split("```", 2)[1]
    words = set(re.findall(r"[a-z_0-9]+", block))
    doc = to_json(self_wls)
    missing = [k for k in doc if k not in words]
    for key in ("residuals", "validation", "identifiability", "chi2", "uncertainty", "nominal"):
        if isinstance(doc[key], dict):
            missing += [f"{key}.{k}" for k in doc[key] if k not in words]
    missing += [f"pair_errors.{k}" for k in doc["pair_errors"][0] if k not in words]
    assert not missing
