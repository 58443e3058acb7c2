"""Whole-arm protection on Baxter: the tool-only filter misses what the arm hits.

Four 6-s runs (two obstacle layouts, tool guarded vs arm guarded). Distances
of every point are recomputed from the logged q with forward kinematics.
"""

import numpy as np
import pytest

from ptsf_drake.whole_arm import ARM_POINT_NAMES, ARM_POINTS, cases, point_distances

pytestmark = pytest.mark.slow
TOL_M = 5e-4  # the project's safety tolerance (DESIGN.md, claim 1)


@pytest.fixture(scope="module")
def runs():
    out = {}
    for case in cases("ptsf"):
        for label, guarded in (("tool", ARM_POINTS[:1]), ("arm", ARM_POINTS)):
            log, summary = case.run(guarded)
            d = dict(
                zip(ARM_POINT_NAMES, point_distances(log).min(axis=0), strict=True)
            )
            out[case.name, label] = (log, summary, d)
    return out


def test_kinematic_tool_distance_agrees_with_the_logged_tool(runs):
    _, summary, d = runs["paper scenario", "tool"]
    assert d["tool"] == pytest.approx(summary["min_sphere_distance_m"], abs=1e-9)


def test_paper_scenario_tool_only_lets_the_hand_and_wrist_through(runs):
    _, _, d = runs["paper scenario", "tool"]
    assert d["tool"] >= -TOL_M
    assert d["hand"] < -0.1  # 130 mm deep
    assert d["wrist"] < -0.01


def test_paper_scenario_whole_arm_keeps_every_point_out_and_finishes(runs):
    log, summary, d = runs["paper scenario", "arm"]
    assert min(d.values()) >= -TOL_M
    assert summary["qp_failures"] == 0
    assert summary["final_table_gap_m"] <= 2e-3
    assert summary["final_tool_error_m"] <= 3e-3
    # One row per (obstacle, point): 2 obstacles x 5 points.
    assert len(log.barrier_names) == 10


def test_forearm_sphere_is_invisible_to_the_tool_only_filter(runs):
    log, _, d = runs["sphere in the forearm's path", "tool"]
    assert d["tool"] > 0.15  # the tool is never near it ...
    assert d["lower forearm"] < -0.01  # ... the forearm goes through
    assert d["wrist"] < -0.05
    # The sphere row never binds; only the table acts, at the very end.
    sphere_row = log.barrier_names.index("sphere0")
    assert not log.active[:, sphere_row].any()


def test_forearm_sphere_whole_arm_keeps_every_point_out(runs):
    log, summary, d = runs["sphere in the forearm's path", "arm"]
    assert min(d.values()) >= -TOL_M
    assert summary["qp_failures"] == 0
    # The arm has to bend around the sphere; the tool still ends on the table.
    assert summary["final_table_gap_m"] <= 5e-3
    assert summary["final_tool_error_m"] <= 1e-2
    rows = [i for i, n in enumerate(log.barrier_names) if n.startswith("sphere0")]
    assert np.any(log.active[:, rows])
