"""tools/refine_per_parameter.py and tools/refine_oracle.py: the tables they print and
the oracle's score and sweep, on a stand-in template (tests/helpers.py)."""
from __future__ import annotations

import numpy as np

from scan_to_cad.addon.reconstruct import ReconstructSettings
from scan_to_cad.addon.registry import load_registry

from helpers import scan_mesh, standin_evaluate


def test_refinement_per_parameter_table_marks_what_it_pulls_the_wrong_way():
    from scan_to_cad.tools.refine_per_parameter import table

    rng = np.random.default_rng(0)
    rows = []
    for _ in range(30):
        before = rng.uniform(0.02, 0.1, 4)  # Table_3: upLength, downLength, legHigh, legDia
        after = before * [0.5, 1.0, 1.0, 1.0] + [0.0, 0.0, 0.0, 0.02]  # legDia worse, downLength held
        rows.append(("Table_3", before, after))
    lines = table(rows)
    marked = [ln.split()[0] for ln in lines if ln.endswith("worse")]
    assert marked == ["legDia"]
    assert lines[0].startswith("Table_3 (n 30)") and lines[-1].startswith("Erm ")


def test_refine_oracle_scores_sweeps_and_tabulates_on_a_scanned_template():
    from scan_to_cad.tools.refine_oracle import fit_score, sweep_refine, table

    reg = load_registry()
    tc = reg.get("Table_3")
    truth = np.array([0.9, 0.55, 0.72, 0.08])  # upLength, downLength, legHigh, legDia
    pose = (0.3, 0.5, -0.2)
    cloud = scan_mesh(*standin_evaluate("Table_3", truth), pose, seed=1)
    wrong = truth - [0.0, 0.13, 0.0, 0.0]  # the legs set 6.5 cm in: a real miss
    for two_sided in (False, True):
        score = fit_score(standin_evaluate, tc, cloud, two_sided)
        assert score(truth, pose) < 0.004 < score(wrong, pose)
    # From the wrong start the sweep alone (a refinement of one evaluation after it) reaches the
    # truth's leg spread; it keeps the pipeline's fit where that scores best.
    score = fit_score(standin_evaluate, tc, cloud, True)
    p = sweep_refine(standin_evaluate, tc, cloud, wrong, pose, wrong, pose, set(),
                     ReconstructSettings(refine_evaluations=1), score)
    assert abs(p[1] - truth[1]) < 0.02 and score(p, pose) < score(wrong, pose)
    assert np.array_equal(sweep_refine(standin_evaluate, tc, cloud, wrong, pose, truth, pose, {0, 1, 2, 3},
                                       ReconstructSettings(), score), truth)
    rows = [{"class": "Table_3", "names": tc.param_names, "before": np.full(4, 0.1), "after": np.full(4, 0.05),
             "oracle": np.zeros(4), "dev_fit": 0.006, "dev_truth": 0.005, "dev_oracle": 0.005, "truth_dz": 0.001}]
    lines = table(rows)
    assert lines[0].startswith("Table_3 (n 1): Er before 0.100, after 0.050, oracle 0.000")
    assert "Erm before 0.1000, after 0.0500, oracle 0.0000" in lines[-3]
    assert lines[-2].endswith("the truth fits better in 1.00")
