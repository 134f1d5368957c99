"""tools/ab_reconstruct.py --paired: both versions in one process on the same room; the
checkout against itself must score the same, and a setting given to this checkout's runs
must reach them."""
from __future__ import annotations

import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.mark.slow
def test_paired_run_of_the_checkout_against_itself_scores_the_same(tmp_path, capsys):
    from scan_to_cad.tools.ab_reconstruct import paired

    kw = {"n_instances": 2, "n_sensors": 2}
    same = paired(ROOT, [240100], str(tmp_path), speed=False, repeats=1, room_kw=kw)
    assert set(same) == {"base", "new"} and same["base"]["truth"] == 2
    for key in ("recall", "precision", "matched", "objects", "Erm_after", "Erm_before", "mean_dev"):
        assert same["base"][key] == same["new"][key], key
    # this checkout's runs without the refinement: its objects keep the network's parameters
    off = paired(ROOT, [240100], str(tmp_path), speed=False, repeats=1, room_kw=kw, new_settings=["refine=false"])
    assert off["new"]["refined_share"] == 0.0 and off["base"]["refined_share"] > 0.0
    assert off["new"]["Erm_after"] == off["new"]["Erm_before"]
    assert "settings ['refine=false']" in capsys.readouterr().out
