"""ptsf.safety_summary: the closest approach per obstacle and per control
point of a logged run, against the planar arm's forward kinematics by hand."""

import numpy as np
import pytest
from pydrake.systems.primitives import VectorLog

import ptsf_drake as ptsf
from ptsf_drake.errors import ConfigurationError

# The planar arm (conftest): joints about y, links of 0.5 and 0.4 m along z;
# the elbow (link2's origin) at 0.5 (sin q1, 0, cos q1), the tip 0.4 m on.
T = np.linspace(0.0, 2.0, 201)
Q = np.column_stack([np.sin(1.5 * T), 0.8 - 0.6 * T])
BALL = dict(center_m=[0.75, 0.0, 0.4], radius_m=0.1)  # the tip passes through
POST = dict(center_m=[-0.3, 0.0, 0.3], radius_m=0.05)


def _by_hand():
    """Distances by the arm's geometry: {(obstacle, point): (min, t)}."""
    elbow = 0.5 * np.column_stack([np.sin(Q[:, 0]), 0 * T, np.cos(Q[:, 0])])
    a = Q[:, 0] + Q[:, 1]
    tip = elbow + 0.4 * np.column_stack([np.sin(a), 0 * T, np.cos(a)])
    out = {}
    for name, s in (("ball", BALL), ("post", POST)):
        for point, p in (("tip", tip), ("link2", elbow)):
            d = np.linalg.norm(p - s["center_m"], axis=1) - s["radius_m"]
            out[name, point] = (d.min(), T[np.argmin(d)])
    return out


@pytest.fixture
def barriers():
    tip, elbow = ptsf.ControlPoint("tip"), ptsf.ControlPoint("link2")
    shapes = [
        ptsf.SphereBarrier(**BALL, name="ball"),
        ptsf.SphereBarrier(**POST, name="post"),
    ]
    return [
        *ptsf.whole_arm_barriers(shapes, [tip, elbow]),
        ptsf.JointLimitBarrier(joint="elbow", side="lower", limit=-2.0),
    ]


def test_closest_approach_per_pair_per_obstacle_and_per_point(planar_arm, barriers):
    dut = ptsf.safety_summary(planar_arm, barriers, t=T, q=Q)
    hand = _by_hand()
    assert {(a.obstacle, a.point) for a in dut.approaches} == set(hand)
    for a in dut.approaches:
        d, t = hand[a.obstacle, a.point]
        assert a.distance_m == pytest.approx(d, abs=1e-12)
        assert a.t_s == t
    for name in ("ball", "post"):
        want = min(hand[name, p][0] for p in ("tip", "link2"))
        assert dut.per_obstacle()[name].distance_m == pytest.approx(want, abs=1e-12)
    for point in ("tip", "link2"):
        want = min(hand[o, point][0] for o in ("ball", "post"))
        assert dut.per_point()[point].distance_m == pytest.approx(want, abs=1e-12)
    assert dut.closest().distance_m == min(d for d, _ in hand.values())
    assert dut.closest().distance_m < 0  # this path enters the ball
    assert dut.not_measured == ["elbow:lower"]
    assert "ball" in str(dut) and dut.as_dict()["per_obstacle"]["post"]["point"]


def test_a_drake_log_of_the_state_gives_the_same(planar_arm, barriers):
    log = VectorLog(4)
    for t, q in zip(T, Q, strict=True):
        log.AddData(t, np.concatenate([q, [0.0, 0.0]]))
    from_log = ptsf.safety_summary(planar_arm, barriers, log)
    assert from_log == ptsf.safety_summary(planar_arm, barriers, t=T, q=Q)


def test_an_offset_point_is_named_with_its_offset(planar_arm):
    point = ptsf.ControlPoint("link2", p_BQ_m=(0.0, 0.0, 0.2))
    rows = [ptsf.PointBarrier(ptsf.SphereBarrier(**BALL, name="ball"), point)]
    (a,) = ptsf.safety_summary(planar_arm, rows, t=T, q=Q).approaches
    assert a.point == "link2@[0, 0, 0.2]"
    a2 = Q[:, 0] + Q[:, 1]  # link2's z after the elbow
    mid = 0.5 * np.column_stack([np.sin(Q[:, 0]), 0 * T, np.cos(Q[:, 0])])
    mid += 0.2 * np.column_stack([np.sin(a2), 0 * T, np.cos(a2)])
    d = np.linalg.norm(mid - BALL["center_m"], axis=1) - BALL["radius_m"]
    assert a.distance_m == pytest.approx(d.min(), abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({}, "pass a log"),
        (
            {"t": T, "q": Q[:, :1]},
            r"q has shape \(201, 1\); it must be \(len\(t\), nq\) = \(201, 2\)",
        ),
        ({"t": T[:0], "q": Q[:0]}, "no sample"),
    ],
)
def test_bad_input_is_named(planar_arm, barriers, kwargs, message):
    with pytest.raises(ConfigurationError, match=message):
        ptsf.safety_summary(planar_arm, barriers, **kwargs)
