"""The filter engine (ptsf_drake/engine.py) called with no diagram.

``FilterEngine.Solve`` must be the SafetyFilter's tick: the same torque and
diagnostics, bit for bit, on a sequence of random states of Baxter's arm with
static and moving obstacles, joint limits and torque limits.
"""

import numpy as np
import pytest

from ptsf_drake.barriers import (
    MovingSphereBarrier,
    PlaneBarrier,
    PointBarrier,
    SphereBarrier,
    joint_limit_barriers,
)
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.engine import QP_SOLVED, FilterEngine
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import FilterHarness


def _filter_args(plant):
    points = [ControlPoint(frame=TOOL_FRAME), ControlPoint(frame="right_wrist")]
    shapes = [
        SphereBarrier(center_m=[0.7, -0.4, 0.25], radius_m=0.1, name="ball"),
        PlaneBarrier(offset_m=-0.3, name="table"),
        MovingSphereBarrier(radius_m=0.08, name="drone"),
    ]
    barriers = [PointBarrier(barrier=s, point=p) for s in shapes for p in points]
    barriers += joint_limit_barriers(plant, margin_rad=0.05)
    effort = np.full(7, 40.0)
    return dict(
        plant=plant,
        barriers=barriers,
        schedule=PrescribedTimeSchedule(T=3.0, c=2.0, mu2_max=1e3),
        torque_limits=(-effort, effort),
        margin_rad_s2=0.2,
    )


def test_solve_is_the_filters_tick_bit_for_bit():
    plant = MakeBaxterPlant()
    args = _filter_args(plant)
    engine = FilterEngine(**args)
    sf = SafetyFilter(**args)
    harness = FilterHarness(sf)
    terms = RobotTerms(plant)
    rng = np.random.default_rng(3)
    lo, hi = plant.GetPositionLowerLimits() + 0.1, plant.GetPositionUpperLimits() - 0.1
    solved = 0
    for k in range(60):
        q, v = rng.uniform(lo, hi), rng.normal(scale=0.5, size=7)
        terms.Update(q, v)
        tau_nom = terms.bias + rng.normal(scale=10.0, size=7)
        motion = np.r_[rng.uniform(0.4, 0.9, 3), rng.normal(size=6)]
        t = 0.04 * k
        sf.get_motion_input_port("drone").FixValue(harness.context, motion)
        values = harness.Tick(t, q, v, tau_nom)
        got = engine.Solve(t, q, v, tau_nom, motions={"drone": motion})
        assert np.array_equal(got.tau_safe, harness.safe_torque(values))
        want = harness.diagnostics(values)
        for name, value in want.items():
            assert np.array_equal(got.diagnostics[name], value, equal_nan=True), name
        solved += got.diagnostics["qp_rounds"][0] > 0
        assert got.status == want["qp_status"][0]
        if got.status == QP_SOLVED and got.diagnostics["qp_rounds"][0]:
            # The commanded nu meets every row (eqs. 25-26) within tolerance.
            A, a, _, _ = sf.CalcRows(t, q, v, harness.context)
            assert np.min(A @ got.nu - a) >= -1e-6 * (1.0 + np.abs(a).max())
    assert solved > 10  # the QP's path, not only the skip


def test_solve_needs_the_moving_obstacles_motion():
    plant = MakeBaxterPlant()
    engine = FilterEngine(**_filter_args(plant))
    with pytest.raises(ConfigurationError, match="drone_motion"):
        engine.Solve(0.0, np.zeros(7), np.zeros(7), np.zeros(7))


def test_an_engine_without_barriers_clips_the_nominal_torque():
    plant = MakeBaxterPlant()
    engine = FilterEngine(
        plant=plant,
        barriers=[],
        schedule=PrescribedTimeSchedule(T=3.0, c=2.0, mu2_max=1e3),
        torque_limits=(np.full(7, -5.0), np.full(7, 5.0)),
    )
    tau_nom = np.linspace(-9.0, 9.0, 7)
    got = engine.Solve(0.0, np.zeros(7), np.zeros(7), tau_nom)
    np.testing.assert_array_equal(got.tau_safe, np.clip(tau_nom, -5.0, 5.0))
    assert got.diagnostics["torque_limits_active"][0] == 4
    assert got.nu is None and got.status == QP_SOLVED
