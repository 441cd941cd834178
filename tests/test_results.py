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
    u = self_wls.estimate.nominal.uncertainty
    worse = [n for n, s in zip(self_wls.names, self_wls.sigmas) if s > prior_sigma(n, u)]
    assert worse and all(n.startswith("a") for n in worse)  # anchors up to ~115 mm against a 20 mm prior
    warning = next(w for w in self_wls.warnings if "worse by the data than by the prior" in w)
    assert warning.startswith(f"{len(worse)} parameters")
    prior = u.anchor
    worst = self_wls.names[int(np.argmax(self_wls.sigmas))]
    assert f"{worst} σ {self_wls.sigma(worst) * 1e3:.1f} mm (prior {prior * 1e3:.1f} mm)" in warning


def test_validation_worse_than_nominal_is_warned(self_wls):
    di = self_wls.validation.displacement_initial
    worse = replace(self_wls, validation=replace(self_wls.validation, displacement_final=replace(di, orienting=di.orienting * 1.5)))
    warnings = fit_warnings(worse)
    assert any(w.startswith("the validation orienting error is") and "makes orienting worse" in w for w in warnings)
    assert not any("positioning error is" in w for w in fit_warnings(self_wls))


def test_a_calibration_that_fits_gets_no_such_warning(odr):
    assert fit_warnings(odr) == [] and odr.warnings == []


def test_summary_columns_hold_four_digit_millimetres(odr):
    """σ of 1234.56 mm and 38.26 mm side by side stay separate numbers, under their headers."""
    C = odr.covariance.matrix.copy()
    j = odr.names.index("a2.y")
    C[j, j] = 1.23456**2
    text = summary(replace(odr, covariance=replace(odr.covariance, matrix=C)))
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


def test_results_json_round_trips_through_the_typed_loader(self_wls, data, tmp_path):
    """write_results → load_results gives back what the Result holds, typed."""
    import json

    from factorgraph_cal.results import SCHEMA_VERSION, ResultsFile, load_results, write_results

    write_results(self_wls, tmp_path, data[1])
    assert json.loads((tmp_path / "results.json").read_text())["schema_version"] == SCHEMA_VERSION == 1
    back = load_results(tmp_path)
    assert isinstance(back, ResultsFile) and back.schema_version == 1 and back.directory == tmp_path
    dg, v = self_wls.diagnostics, self_wls.validation
    assert (back.method, back.self_calibration, back.converged, back.iterations) == ("wls", True, dg.converged, dg.iterations)
    assert back.gauge == self_wls.estimate.gauge and back.warnings == self_wls.warnings
    assert back.covariance.names == self_wls.names
    np.testing.assert_array_equal(back.covariance.matrix, self_wls.covariance.matrix)
    assert back.covariance.sigma("a3.z") == self_wls.sigma("a3.z")
    assert back.correlated_pairs == self_wls.covariance.correlated_pairs()
    assert (back.chi2.value, back.chi2.dof) == (dg.chi2, dg.dof)
    assert back.stages == dg.stages and back.outliers == dg.outliers
    np.testing.assert_array_equal(back.residual_details.identification.final, dg.final_residuals)
    np.testing.assert_array_equal(back.residual_details.validation.initial, v.initial)
    assert back.residual_details.validation.ids == v.ids
    assert back.pair_errors[0].pair == tuple(v.displacement_final.pairs[0])
    assert back.validation.orienting_error_pct.final_mean == float(v.displacement_final.orienting.mean())
    assert back.uncertainty == self_wls.estimate.nominal.uncertainty
    np.testing.assert_array_equal(back.nominal.anchors, self_wls.estimate.nominal.anchors)
    np.testing.assert_allclose(back.cables[2].anchor, self_wls.robot.anchors[2])
    assert back.identifiability.rank == dg.identifiability.rank and back.identifiability.size == len(dg.identifiability.names) == 32 - 6
    np.testing.assert_allclose(back.robot().anchors, self_wls.robot.anchors)
    assert back.nominal_robot().name == self_wls.estimate.nominal.name


def _rewrite(directory, change):
    import json

    path = directory / "results.json"
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))
    return path


def test_a_newer_or_missing_schema_version_is_refused_in_one_line(odr, tmp_path):
    from factorgraph_cal.io import InputError
    from factorgraph_cal.results import load_results, write_results

    write_results(odr, tmp_path)
    path = _rewrite(tmp_path, lambda d: d.update(schema_version=99))
    with pytest.raises(InputError) as exc:
        load_results(tmp_path)
    assert str(exc.value) == f"{path}: key schema_version: 99 is newer than this factorgraph-cal reads (1): upgrade factorgraph-cal"
    _rewrite(tmp_path, lambda d: d.pop("schema_version"))
    with pytest.raises(InputError) as exc:
        load_results(tmp_path)
    assert len(str(exc.value).splitlines()) == 1 and str(exc.value).startswith(f"{path}: key schema_version: missing")


def test_a_missing_key_is_named(odr, tmp_path):
    from factorgraph_cal.io import InputError
    from factorgraph_cal.results import load_results, write_results

    write_results(odr, tmp_path)
    path = _rewrite(tmp_path, lambda d: d["residuals"]["identification"].pop("final_mean"))
    with pytest.raises(InputError) as exc:
        load_results(tmp_path)
    assert str(exc.value) == f"{path}: key residuals.identification.final_mean: missing"
    _rewrite(tmp_path, lambda d: d["cables"][3].pop("offset_sigma"))
    with pytest.raises(InputError, match=r"key cables\[3\]\.offset_sigma: missing"):
        load_results(tmp_path)
    with pytest.raises(InputError, match="results.json: not found"):
        load_results(tmp_path / "nowhere")


def test_validation_fk_to_an_inconsistent_residual_is_counted_apart_and_recorded(odr, data, tmp_path):
    """Issue 11 §4: FK_LS that converges to a residual inconsistent with σ_cable_length is counted apart,
    in the Result, the summary and results.json. The bundled nominal offsets are centimetres off, so
    FK with the nominal parameters fits no validation configuration; with the identified ones every one."""
    from factorgraph_cal.results import load_results, write_results

    v = odr.validation
    assert v.fk_inconsistent_initial == list(v.ids) and v.fk_inconsistent_final == []
    assert not any("inconsistent with σ_cable_length" in w for w in odr.warnings)
    assert "validation FK inconsistent" in summary(odr)
    write_results(odr, tmp_path, data[1])
    back = load_results(tmp_path).residuals.validation
    assert back.fk_inconsistent_initial == list(v.ids) and back.fk_inconsistent_final == []


def test_a_validation_configuration_the_identified_model_cannot_fit_is_warned(data):
    """A 20 mm error on one validation cable length (200 σ): FK_LS with the identified parameters converges
    to an inconsistent residual there, and the warning names the configuration."""
    robot, meas = data
    k = int(np.flatnonzero(meas.sets == "validation")[0])
    rho = meas.rho.copy()
    rho[k, 0] += 0.02
    result = calibrate(robot, replace(meas, rho=rho), method="odr")
    assert result.validation.fk_inconsistent_final == [meas.ids[k]]
    assert any("inconsistent with σ_cable_length" in w and meas.ids[k] in w for w in result.warnings)
