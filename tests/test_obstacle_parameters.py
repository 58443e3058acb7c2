"""Obstacle geometry as context parameters: one built filter, many obstacles."""

import numpy as np
import pytest
from pydrake.math import RollPitchYaw
from pydrake.systems.analysis import Simulator

from ptsf_drake.barriers import (
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    MovingSphereBarrier,
    PlaneBarrier,
    SphereBarrier,
    joint_limit_barriers,
    whole_arm_barriers,
)
from ptsf_drake.errors import ConfigurationError, UnsafeInitialStateError
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import FilterHarness

POINTS = [ControlPoint(frame="tip"), ControlPoint(frame="link2", p_BQ_m=(0, 0, 0.2))]
RADII = [0.0, 0.05]
SCHEDULE = PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25, blend=2.5)

# (obstacle as built, the same kind of obstacle elsewhere, and that geometry
# as SetObstacleParameters keywords)
CASES = [
    (
        SphereBarrier(center_m=[0.3, 0.0, 0.6], radius_m=0.1, name="ob"),
        SphereBarrier(center_m=[0.5, 0.1, 0.2], radius_m=0.15, name="ob"),
        {"center_m": [0.5, 0.1, 0.2], "radius_m": 0.15},
    ),
    (
        PlaneBarrier(normal=[0, 0, 1], offset_m=-0.2, name="ob"),
        PlaneBarrier(normal=[1.0, 0.0, 1.0], offset_m=-0.3, name="ob"),
        {"normal": np.array([1.0, 0.0, 1.0]) / np.sqrt(2), "offset_m": -0.3},
    ),
    (
        BoxBarrier(center_m=[0.4, 0, 0.4], half_extents_m=[0.1, 0.2, 0.15], name="ob"),
        BoxBarrier(
            center_m=[0.5, 0.0, 0.3],
            half_extents_m=[0.12, 0.1, 0.2],
            R_WB=RollPitchYaw(0.2, 0.4, -0.3).ToRotationMatrix(),
            clearance_m=0.02,
            name="ob",
        ),
        {
            "center_m": [0.5, 0.0, 0.3],
            "half_extents_m": [0.12, 0.1, 0.2],
            "R_WB": RollPitchYaw(0.2, 0.4, -0.3).ToRotationMatrix().matrix(),
            "clearance_m": 0.02,
        },
    ),
    (
        CapsuleBarrier(
            start_m=[0.2, -0.1, 0.3], end_m=[0.6, 0.1, 0.5], radius_m=0.08, name="ob"
        ),
        CapsuleBarrier(
            start_m=[0.1, 0.0, 0.2], end_m=[0.4, 0.0, 0.7], radius_m=0.05, name="ob"
        ),
        {"start_m": [0.1, 0.0, 0.2], "end_m": [0.4, 0.0, 0.7], "radius_m": 0.05},
    ),
    (
        CylinderBarrier(
            start_m=[0.5, -0.2, 0.0], end_m=[0.5, 0.2, 0.2], radius_m=0.1, name="ob"
        ),
        CylinderBarrier(
            start_m=[0.4, -0.1, 0.1],
            end_m=[0.6, 0.1, 0.3],
            radius_m=0.12,
            clearance_m=0.01,
            name="ob",
        ),
        {
            "start_m": [0.4, -0.1, 0.1],
            "end_m": [0.6, 0.1, 0.3],
            "radius_m": 0.12,
            "clearance_m": 0.01,
        },
    ),
]


def _filter(planar_arm, obstacle, **kwargs):
    barriers = whole_arm_barriers([obstacle], POINTS, radii_m=RADII)
    return SafetyFilter(
        plant=planar_arm,
        barriers=barriers + joint_limit_barriers(planar_arm, margin_rad=0.1),
        schedule=SCHEDULE,
        **kwargs,
    )


def _states(n=6, seed=3):
    rng = np.random.default_rng(seed)
    return [(rng.uniform(-1.5, 1.5, 2), rng.normal(size=2)) for _ in range(n)]


@pytest.mark.parametrize(
    "built, moved, geometry", CASES, ids=[type(c[0]).__name__ for c in CASES]
)
def test_set_parameters_give_the_rows_of_a_filter_built_that_way(
    planar_arm, built, moved, geometry
):
    """Rows (A, a, h, hdot) of a context whose obstacle was set equal, to
    round-off, those of a filter built with that obstacle; each row keeps its
    own growth (the link radius) and other contexts keep theirs."""
    dut = _filter(planar_arm, built)
    reference = _filter(planar_arm, moved)
    assert dut.obstacle_names() == ["ob"]
    context, other = dut.CreateDefaultContext(), dut.CreateDefaultContext()
    assert set(dut.GetObstacleParameters(context, "ob")) == set(geometry)
    dut.SetObstacleParameters(context, "ob", **geometry)
    got = dut.GetObstacleParameters(context, "ob")
    for key, value in geometry.items():
        np.testing.assert_allclose(got[key], value, atol=1e-15)
    for q, v in _states():
        for t in (0.5, 4.0):
            rows = dut.CalcRows(t, q, v, context)
            for x, y in zip(rows, reference.CalcRows(t, q, v), strict=True):
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
            for x, y in zip(
                dut.CalcRows(t, q, v, other), dut.CalcRows(t, q, v), strict=True
            ):
                np.testing.assert_array_equal(x, y)
    # A clone of the context keeps its geometry.
    q, v = _states(1)[0]
    for x, y in zip(
        dut.CalcRows(1.0, q, v, context.Clone()),
        dut.CalcRows(1.0, q, v, context),
        strict=True,
    ):
        np.testing.assert_array_equal(x, y)


def test_a_row_label_sets_one_row_and_the_obstacle_then_disagrees(planar_arm):
    dut = _filter(planar_arm, CASES[0][0])
    context = dut.CreateDefaultContext()
    label = dut.barriers[1].label  # ob@link2
    dut.SetObstacleParameters(context, label, radius_m=0.2)
    assert dut.GetObstacleParameters(context, label)["radius_m"] == 0.2
    assert dut.GetObstacleParameters(context, "ob@tip")["radius_m"] == 0.1
    with pytest.raises(ConfigurationError, match="hold different geometry"):
        dut.GetObstacleParameters(context, "ob")


def test_moving_sphere_radius_is_a_parameter(planar_arm):
    ball = MovingSphereBarrier(radius_m=0.1, name="ball")
    dut = _filter(planar_arm, ball)
    reference = _filter(planar_arm, MovingSphereBarrier(radius_m=0.13, name="ball"))
    context, ref_context = dut.CreateDefaultContext(), reference.CreateDefaultContext()
    motion = np.array([0.3, 0.1, 0.5, 0.2, -0.1, 0.0, 1.0, 0.0, -1.0])
    dut.get_motion_input_port("ball").FixValue(context, motion)
    reference.get_motion_input_port("ball").FixValue(ref_context, motion)
    dut.SetObstacleParameters(context, "ball", radius_m=0.13)
    for q, v in _states():
        for x, y in zip(
            dut.CalcRows(2.0, q, v, context),
            reference.CalcRows(2.0, q, v, ref_context),
            strict=True,
        ):
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "name, geometry, message",
    [
        ("nope", {"radius_m": 0.1}, r"'nope' is not an obstacle .* obstacles: ob"),
        ("ob", {"size": 0.1}, r"obstacle 'ob' \(SphereBarrier\) has no parameter size"),
        ("ob", {"radius_m": -0.1}, r"obstacle 'ob': radius_m=-0.1 must be > 0"),
        ("ob", {"radius_m": float("nan")}, r"obstacle 'ob': radius_m=nan must be"),
        ("ob", {"center_m": [1.0, 2.0]}, r"obstacle 'ob': center_m=\[1.0, 2.0\]"),
    ],
)
def test_bad_values_are_refused_and_nothing_changes(
    planar_arm, name, geometry, message
):
    dut = _filter(planar_arm, CASES[0][0])
    context = dut.CreateDefaultContext()
    before = dut.GetObstacleParameters(context, "ob")
    with pytest.raises(ConfigurationError, match=message):
        dut.SetObstacleParameters(context, name, **geometry)
    after = dut.GetObstacleParameters(context, "ob")
    assert {k: np.asarray(v).tolist() for k, v in after.items()} == {
        k: np.asarray(v).tolist() for k, v in before.items()
    }


def test_a_bad_vector_written_directly_is_refused_at_the_tick(planar_arm):
    dut = _filter(planar_arm, CASES[0][0])
    harness = FilterHarness(dut)
    index = int(dut._parameter_index[0])
    harness.context.get_mutable_numeric_parameter(index).SetFromVector(
        [0.3, 0.0, 0.6, -0.2]
    )
    with pytest.raises(ConfigurationError, match=r"obstacle 'ob': radius_m=-0.2"):
        harness.Tick(0.0, np.zeros(2), np.zeros(2), np.zeros(2))


def test_the_initial_state_check_applies_to_the_set_geometry(planar_arm):
    """The tip at q = 0 is at (0, 0, 0.9): a ball set around it is refused at
    the first tick, naming the row."""
    dut = _filter(planar_arm, CASES[0][0])
    context = dut.CreateDefaultContext()
    dut.get_state_input_port().FixValue(context, np.zeros(4))
    dut.get_nominal_torque_input_port().FixValue(context, np.zeros(2))
    Simulator(dut, context.Clone()).Initialize()  # as built: safe
    dut.SetObstacleParameters(context, "ob", center_m=[0.0, 0.0, 0.95])
    with pytest.raises(UnsafeInitialStateError, match=r"ob@tip \(h="):
        Simulator(dut, context).Initialize()


@pytest.mark.parametrize(
    "built, moved", [c[:2] for c in CASES], ids=[type(c[0]).__name__ for c in CASES]
)
def test_with_parameters_keeps_the_growth_of_the_shape(built, moved):
    """``inflated(b, r).with_parameters(x)`` is ``inflated(B(x), r)``; the
    parameters are the obstacle's as declared, before the growth."""
    grown = built.inflated(0.03).inflated(0.01)
    np.testing.assert_array_equal(grown.parameters(), built.parameters())
    other = grown.with_parameters(moved.parameters())
    expected = moved.inflated(0.04)
    assert other.inflation_m == pytest.approx(0.04)
    for p in np.random.default_rng(1).normal(0.4, 0.4, size=(20, 3)):
        assert other.value(p) == pytest.approx(expected.value(p), abs=1e-14)


def test_a_shape_without_parameter_fields_is_fixed(planar_arm):
    """A user's shape (no ``parameter_fields``) gives the filter no parameter."""

    class Ball(SphereBarrier):
        def __init__(self):
            super().__init__(center_m=[0.0, 0.0, 2.0], radius_m=0.1, name="mine")

    assert Ball().parameters().size == 0
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=whole_arm_barriers([Ball()], POINTS[:1]),
        schedule=SCHEDULE,
    )
    assert dut.obstacle_names() == []
    assert dut.CreateDefaultContext().num_numeric_parameter_groups() == 0
