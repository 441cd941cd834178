"""reports/paper/design.md is what the code makes: its text from the committed per-seed rows, and
those rows recomputed for the first seed in each workspace."""

import json

import numpy as np
import pytest

from conftest import ROOT
from factorgraph_cal.files.io import load_truth
from factorgraph_cal.paper.design_study import ROWS_FILE, WORKSPACES, design_text, rows_from_json, run_seed
from factorgraph_cal.paper.tables import FOLDERS, PAPER

PAPER_DIR = ROOT / "reports" / "paper"


@pytest.fixture(scope="module")
def committed():
    return rows_from_json(json.loads((PAPER_DIR / ROWS_FILE).read_text()))


def test_committed_design_md_is_the_text_of_its_rows(committed):
    seeds, by_workspace = committed
    assert seeds == list(range(1, 21)) and len(by_workspace) == len(WORKSPACES)
    assert (PAPER_DIR / "design.md").read_text() == design_text(seeds, by_workspace)


@pytest.mark.parametrize("w", range(len(WORKSPACES)))
def test_committed_design_rows_are_what_the_code_makes(committed, w):
    """The first seed of each workspace, run again (one dataset: the four methods, designed and random)."""
    seeds, by_workspace = committed
    truth = load_truth(ROOT / "data" / "reelax8" / "truth.toml")[0]
    workspace, deg = WORKSPACES[w]
    fresh = run_seed(truth, seeds[0], workspace, deg)
    for key in PAPER:
        stored = by_workspace[w][key][0]
        assert set(fresh[key]) == set(stored), FOLDERS[key]
        for name, value in fresh[key].items():
            np.testing.assert_allclose(value, stored[name], rtol=1e-6, err_msg=f"{FOLDERS[key]} {name}")
