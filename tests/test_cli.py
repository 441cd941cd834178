"""The command line explains itself and starts fast: help without the solver, every option described
with its default, choices from the library's constants, exit codes in one table."""
import argparse
import subprocess
import sys

import pytest

from conftest import ROOT
from factorgraph_cal import cli

HEAVY = ("gtsam", "scipy.stats", "pandas", "matplotlib")


def imported_modules(*args) -> set[str]:
    """Modules a fresh interpreter imports running the command (python -X importtime lists each)."""
    run = subprocess.run([sys.executable, "-X", "importtime", "-m", "factorgraph_cal.cli", *args], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = [ln.split("|")[-1] for ln in run.stderr.splitlines() if ln.startswith("import time:")]
    return {ln.strip() for ln in lines}


@pytest.mark.parametrize("args", [("--help",), ("report", "--help"), ("serve", "--help")])
def test_help_imports_nothing_heavy(args):
    modules = imported_modules(*args)
    assert "argparse" in modules  # the listing works
    assert not [m for m in HEAVY if m in modules], sorted(m for m in modules if m.split(".")[0] in ("gtsam", "scipy", "pandas", "matplotlib"))


def test_importing_the_package_is_lazy_and_its_api_complete():
    code = ("import sys, factorgraph_cal as fc; assert 'gtsam' not in sys.modules and 'pandas' not in sys.modules; "
            "import factorgraph_cal.certify, factorgraph_cal.simulate; "
            "assert callable(fc.certify) and callable(fc.simulate) and callable(fc.calibrate); "
            "assert all(getattr(fc, n) is not None for n in fc.__all__)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def _subparsers(parser):
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_every_argument_is_described_with_its_default():
    subs = _subparsers(cli.build_parser())
    assert set(subs) == set(cli.COMMANDS)
    for name, p in subs.items():
        text = p.format_help()
        for action in p._actions:
            if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
                continue
            assert action.help, f"{name} {action.dest} has no help"
            if action.option_strings and action.nargs != 0 and action.default is not None:
                assert "default" in p.formatter_class(name)._get_help_string(action), f"{name} {action.dest}"
        if name in ("calibrate", "stream"):
            assert "(default: odr)" in " ".join(text.split())


def test_choices_are_the_library_constants():
    from factorgraph_cal.graph import KERNELS, METHODS
    from factorgraph_cal.simulate import SAMPLINGS
    from factorgraph_cal.solve import SCHEMES

    subs = _subparsers(cli.build_parser())
    for command in ("calibrate", "stream"):
        options = {a.dest: a for a in subs[command]._actions}
        assert tuple(options["method"].choices) == METHODS and tuple(options["robust"].choices) == KERNELS
    assert tuple({a.dest: a for a in subs["calibrate"]._actions}["scheme"].choices) == SCHEMES
    assert tuple({a.dest: a for a in subs["simulate"]._actions}["sampling"].choices) == SAMPLINGS


def test_a_bad_choice_is_refused_with_exit_code_2():
    run = subprocess.run([sys.executable, "-m", "factorgraph_cal.cli", "calibrate", "r.toml", "m.csv", "--out", "x", "--robust", "welch"],
                         capture_output=True, text=True)
    assert run.returncode == 2 and "invalid choice: 'welch'" in run.stderr and "Traceback" not in run.stderr


def test_exit_codes_are_listed_in_the_help_and_the_readme():
    run = subprocess.run([sys.executable, "-m", "factorgraph_cal.cli", "--help"], capture_output=True, text=True)
    readme = (ROOT / "README.md").read_text()
    for code, meaning in cli.EXIT_CODES.items():
        assert f"  {code}  {meaning}" in run.stdout
        assert f"{code} {meaning}" in readme
