"""The terminal summary and the warnings a solution gets when the other checks would let it pass."""

from dataclasses import replace

import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.calibration.results import fit_warnings, prior_sigma, summary
from factorgraph_cal.calibration.solve import calibrate
from factorgraph_cal.files.io import load_measurements, load_robot

DATA = ROOT / "data" / "reelax8"


@pytest.fixture(scope="module")
def data():
    robot = load_robot(DATA / "robot.toml")
    return robot, load_measurements(DATA / "measurements.csv", robot)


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
    worse = replace(
        self_wls,
        validation=replace(self_wls.validation, displacement_final=replace(di, orienting=di.orienting * 1.5)),
    )
    warnings = fit_warnings(worse)
    assert any(
        w.startswith("the validation orienting error is") and "makes orienting worse" in w for w in warnings
    )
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
    assert (
        row.index("1234.56") + len("1234.56") == header.rindex(" y") + 2
    )  # right-aligned under the σ column's y


def test_every_results_json_key_is_documented_in_the_readme(self_wls):
    import re

    from doc_pages import section
    from factorgraph_cal.calibration.results import to_json

    block = section("### Output").split("```", 2)[1]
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

    from factorgraph_cal.calibration.results import SCHEMA_VERSION, ResultsFile, load_results, write_results

    write_results(self_wls, tmp_path, data[1])
    assert json.loads((tmp_path / "results.json").read_text())["schema_version"] == SCHEMA_VERSION == 1
    back = load_results(tmp_path)
    assert isinstance(back, ResultsFile) and back.schema_version == 1 and back.directory == tmp_path
    dg, v = self_wls.diagnostics, self_wls.validation
    assert (back.method, back.self_calibration, back.converged, back.iterations) == (
        "wls",
        True,
        dg.converged,
        dg.iterations,
    )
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
    assert (
        back.identifiability.rank == dg.identifiability.rank
        and back.identifiability.size == len(dg.identifiability.names) == 32 - 6
    )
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
    from factorgraph_cal.calibration.results import load_results, write_results
    from factorgraph_cal.files.io import InputError

    write_results(odr, tmp_path)
    path = _rewrite(tmp_path, lambda d: d.update(schema_version=99))
    with pytest.raises(InputError) as exc:
        load_results(tmp_path)
    assert (
        str(exc.value)
        == f"{path}: key schema_version: 99 is newer than this factorgraph-cal reads (1): upgrade"
        " factorgraph-cal"
    )
    _rewrite(tmp_path, lambda d: d.pop("schema_version"))
    with pytest.raises(InputError) as exc:
        load_results(tmp_path)
    assert len(str(exc.value).splitlines()) == 1 and str(exc.value).startswith(
        f"{path}: key schema_version: missing"
    )


def test_a_missing_key_is_named(odr, tmp_path):
    from factorgraph_cal.calibration.results import load_results, write_results
    from factorgraph_cal.files.io import InputError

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


def _set(path, value):
    """A change of results.json: the value at ``path`` (keys and list indices) set to ``value``."""

    def change(doc):
        for k in path[:-1]:
            doc = doc[k]
        doc[path[-1]] = value(doc[path[-1]]) if callable(value) else value

    return change


WRONG_VALUES = [  # (change, the key named, the reason given)
    (_set(["chi2", "value"], "abc"), "chi2.value", 'expected a number, found "abc"'),
    (_set(["converged"], "yes"), "converged", 'expected true or false, found "yes"'),
    (_set(["iterations"], 3.5), "iterations", "expected an integer, found 3.5"),
    (_set(["warnings"], "none"), "warnings", 'expected a list of strings, found "none"'),
    (_set(["gauge_note"], 7), "gauge_note", "expected a string or null, found 7"),
    (_set(["method"], "lsq"), "method", '"lsq" is not one of wls, odr, chi2'),
    (_set(["cables", 2, "anchor"], [1.0, 2.0]), "cables[2].anchor", "expected 3 numbers, found 2"),
    (
        _set(["cables", 2, "anchor_sigma"], [0.0, "0", 0.0]),
        "cables[2].anchor_sigma",
        'expected an array of numbers, found [0.0, "0", 0.0]',
    ),
    (_set(["nominal", "offsets"], lambda v: v[:-1]), "nominal.offsets", "expected 8 numbers, found 7"),
    (
        _set(["residual_details", "identification", "final"], lambda t: [r[:-1] for r in t]),
        "residual_details.identification.final",
        "expected 30×8 numbers, found 30×7",
    ),
    (
        _set(["covariance", "matrix"], lambda c: c[:-1]),
        "covariance.matrix",
        "expected 32×32 numbers, found 31×32",
    ),
    (_set(["covariance", "names", 0], "q1.x"), "covariance.names", "not a parameter name: 'q1.x'"),
    (
        _set(["cables"], lambda c: c[:-1]),
        "covariance.names",
        "parameters of 8 cables, but the file has 7 in cables",
    ),
    (
        _set(["estimate"], ["anchors"]),
        "estimate",
        '["anchors"] is not the groups of covariance.names (anchors, offsets)',
    ),
    (
        _set(["outlier_details", 0, "cables"], ["1"]),
        "outlier_details[0].cables[0]",
        'expected an integer, found "1"',
    ),
    (
        _set(["identifiability", "singular_values"], [[1.0, 2.0], [3.0]]),
        "identifiability.singular_values",
        "expected an array of numbers, found rows of unequal length: [[1.0, 2.0], [3.0]]",
    ),
    (_set(["cables", 0, "offset"], True), "cables[0].offset", "expected a number, found true"),
    (
        _set(["correlated_pairs", 0], ["a1.x", 0.5]),
        "correlated_pairs[0]",
        'expected a list [string, string, number], found ["a1.x", 0.5]',
    ),
]


@pytest.mark.parametrize("change, key, reason", WRONG_VALUES, ids=[k for _, k, _ in WRONG_VALUES])
def test_a_value_of_the_wrong_type_or_shape_is_named_in_one_line(odr, tmp_path, change, key, reason):
    """Audit 17 Dec item 2: the typed loader checks what it reads (numbers are numbers, arrays have
    the shape of m cables, names match), so a wrong value is one line naming the file and the key."""
    from factorgraph_cal.calibration.results import load_results, write_results
    from factorgraph_cal.files.io import InputError

    write_results(odr, tmp_path)
    assert load_results(tmp_path).chi2.dof == odr.diagnostics.dof  # the file as written loads
    path = _rewrite(tmp_path, change)
    with pytest.raises(InputError) as exc:
        load_results(tmp_path)
    assert str(exc.value) == f"{path}: key {key}: {reason}"


@pytest.mark.parametrize("command", ["report", "certify"])
def test_report_and_certify_of_a_wrong_value_exit_2_with_one_line(odr, data, tmp_path, capsys, command):
    """`certify` crashed on chi2.value = "abc" (a format code applied to a string) and `report`
    accepted it silently: both now say which key of which file, on one line, exit 2, write nothing."""
    from factorgraph_cal import cli
    from factorgraph_cal.calibration.results import write_results

    write_results(odr, tmp_path, data[1])
    path = _rewrite(tmp_path, _set(["chi2", "value"], "abc"))
    before = sorted(p.name for p in tmp_path.iterdir())
    assert (
        cli.main([command, str(tmp_path), *(["--trials", "10", "--quiet"] if command == "certify" else [])])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f'error: {path}: key chi2.value: expected a number, found "abc"']
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_certify_of_poses_that_do_not_match_exits_2_with_one_line(odr, data, tmp_path, capsys):
    """certify reads DIR/poses.csv at the identification configurations of results.json: a missing
    file or configuration is one line naming poses.csv (it was a pandas KeyError traceback)."""
    from factorgraph_cal import cli
    from factorgraph_cal.calibration.results import write_results

    write_results(odr, tmp_path, data[1])
    poses = tmp_path / "poses.csv"
    lines = poses.read_text().splitlines(keepends=True)
    gone = lines[2].split(",")[0]
    poses.write_text("".join(lines[:2] + lines[3:]))
    assert cli.main(["certify", str(tmp_path), "--trials", "10", "--quiet"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: {poses}: no pose of {gone}, identification configurations of results.json"
    ]
    poses.unlink()
    assert cli.main(["certify", str(tmp_path), "--trials", "10", "--quiet"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: {poses}: no such file (calibrate writes it beside results.json)"
    ]


def test_validation_fk_to_an_inconsistent_residual_is_counted_apart_and_recorded(odr, data, tmp_path):
    """Issue 11 §4: FK_LS that converges to a residual inconsistent with σ_cable_length is counted apart,
    in the Result, the summary and results.json. The bundled nominal offsets are centimetres off, so
    FK with the nominal parameters fits no validation configuration; with the identified ones every one."""
    from factorgraph_cal.calibration.results import load_results, write_results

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


def _leaves(doc, at="") -> dict:
    """Every number, string, true/false, null and empty list or object of a JSON document, by its path."""
    if not isinstance(doc, (dict, list)) or not doc:
        return {at: doc}
    out = {}
    for k, v in doc.items() if isinstance(doc, dict) else enumerate(doc):
        out.update(_leaves(v, f"{at}/{k}"))
    return out


def test_the_bundled_calibration_writes_the_committed_results_json(tmp_path, capsys):
    """`calibrate data/reelax8/robot.toml data/reelax8/measurements.csv --method odr --no-report` writes
    tests/golden/reelax8-odr-results.json: the same keys in the same order, the same strings, the
    numbers to rounding. A change of the code that is not meant to change the output holds it."""
    import json

    from factorgraph_cal import cli

    assert (
        cli.main(
            [
                "calibrate",
                str(DATA / "robot.toml"),
                str(DATA / "measurements.csv"),
                "--method",
                "odr",
                "--no-report",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    capsys.readouterr()
    new = _leaves(json.loads((tmp_path / "results.json").read_text()))
    old = _leaves(json.loads((ROOT / "tests" / "golden" / "reelax8-odr-results.json").read_text()))
    assert list(new) == list(old)
    numbers = [k for k, v in old.items() if type(v) in (int, float)]
    assert [new[k] for k in numbers] == pytest.approx([old[k] for k in numbers], rel=1e-6, abs=1e-12)
    assert {k: v for k, v in new.items() if k not in numbers} == {
        k: v for k, v in old.items() if k not in numbers
    }
