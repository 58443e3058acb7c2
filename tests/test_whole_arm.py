"""Whole-arm protection on Baxter: the tool-only filter misses what the arm hits.

Four 6-s runs (two obstacle layouts, tool guarded vs arm guarded). Distances
of every point are recomputed from the logged q with forward kinematics.
"""

import numpy as np
import pytest

import ptsf_drake as ptsf
from ptsf_drake.baxter.whole_arm import (
    ARM_POINT_NAMES,
    ARM_POINTS,
    cases,
    point_distances,
)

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


@pytest.mark.slow
def test_kinematic_tool_distance_agrees_with_the_logged_tool(runs):
    _, summary, d = runs["paper scenario", "tool"]
    assert d["tool"] == pytest.approx(summary["min_sphere_distance_m"], abs=1e-9)


@pytest.mark.slow
def test_paper_scenario_tool_only_lets_the_hand_and_wrist_through(runs):
    _, _, d = runs["paper scenario", "tool"]
    assert d["tool"] >= -TOL_M
    assert d["hand"] < -0.1  # 130 mm deep
    assert d["wrist"] < -0.01


@pytest.mark.slow
def test_paper_scenario_whole_arm_keeps_every_point_out_and_finishes(runs):
    log, summary, d = runs["paper scenario", "arm"]
    assert min(d.values()) >= -TOL_M
    assert summary["qp_failures"] == 0
    assert summary["final_table_gap_m"] <= 2e-3
    assert summary["final_tool_error_m"] <= 3e-3
    # One row per (obstacle, point): 2 obstacles x 5 points.
    assert len(log.barrier_names) == 10


@pytest.mark.slow
def test_forearm_sphere_is_invisible_to_the_tool_only_filter(runs):
    log, _, d = runs["sphere in the forearm's path", "tool"]
    assert d["tool"] > 0.15  # the tool is never near it ...
    assert d["lower forearm"] < -0.01  # ... the forearm goes through
    assert d["wrist"] < -0.05
    # The sphere row never binds; only the table acts, at the very end.
    sphere_row = log.barrier_names.index("sphere0")
    assert not log.active[:, sphere_row].any()


@pytest.mark.slow
def test_forearm_sphere_whole_arm_keeps_every_point_out(runs):
    log, summary, d = runs["sphere in the forearm's path", "arm"]
    assert min(d.values()) >= -TOL_M
    assert summary["qp_failures"] == 0
    # The arm has to bend around the sphere; the tool still ends on the table.
    assert summary["final_table_gap_m"] <= 5e-3
    assert summary["final_tool_error_m"] <= 1e-2
    rows = [i for i, n in enumerate(log.barrier_names) if n.startswith("sphere0")]
    assert np.any(log.active[:, rows])


@pytest.mark.parametrize(
    "shape",
    [
        ptsf.SphereBarrier(center_m=[0.7, -0.4, 0.2], radius_m=0.15),
        ptsf.PlaneBarrier(normal=[0, 0.3, 1], offset_m=-0.05),
        ptsf.CapsuleBarrier(start_m=[0.5, 0, 0], end_m=[0.8, 0.1, 0.3], radius_m=0.05),
    ],
)
def test_inflated_obstacle_keeps_a_ball_of_the_link_radius_out(shape):
    """For the exact shapes, h_inflated(p) >= 0 exactly when distance(p) >= r."""
    r = 0.06
    grown = ptsf.inflated(shape, r)
    rng = np.random.default_rng(0)
    pts = np.array([0.65, -0.2, 0.1]) + rng.uniform(-0.4, 0.4, size=(3000, 3))
    d = np.array([shape.distance(p) for p in pts])
    h = np.array([grown.value(p) for p in pts])
    far = np.abs(d - r) > 2e-3  # away from the capsule's smoothing band
    assert np.array_equal((h >= 0)[far], (d >= r)[far])


def test_inflated_box_adds_to_its_clearance():
    box = ptsf.BoxBarrier(
        center_m=[0, 0, 0], half_extents_m=[0.1] * 3, clearance_m=0.01
    )
    assert ptsf.inflated(box, 0.05).clearance_m == pytest.approx(0.06)
    with pytest.raises(ptsf.ConfigurationError, match=r"radius_m=-0\.1"):
        ptsf.inflated(box, -0.1)


def test_whole_arm_barriers_pairs_every_obstacle_with_every_point():
    ball = ptsf.SphereBarrier(center_m=[0, 0, 0], radius_m=0.1)
    table = ptsf.PlaneBarrier(offset_m=0.0, name="table")
    points = [
        ptsf.ControlPoint("right_tool"),
        ptsf.ControlPoint("right_upper_forearm"),
        ptsf.ControlPoint("right_upper_forearm", (0, 0, 0.135)),
    ]
    rows = ptsf.whole_arm_barriers([ball, table], points, radii_m=[0, 0.06, 0.06])
    assert [r.label for r in rows] == [
        "sphere@right_tool",
        "sphere@right_upper_forearm#0",
        "sphere@right_upper_forearm#1",
        "table@right_tool",
        "table@right_upper_forearm#0",
        "table@right_upper_forearm#1",
    ]
    assert rows[1].barrier.radius_m == pytest.approx(0.16)
    assert rows[0].barrier is ball
    assert rows[5].point == points[2]
    with pytest.raises(ptsf.ConfigurationError, match="one per point"):
        ptsf.whole_arm_barriers([ball], points, radii_m=[0.1])
