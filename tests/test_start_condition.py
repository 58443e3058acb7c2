"""The filter's start condition (13), for the PTSf and the ESf.

The row ``hddot + k1 hdot + k0 h >= 0`` factors as ``d/dt y2 + (k1 - r) y2
>= 0`` with ``y2 = hdot + r h`` exactly when ``k0 = dr/dt + r (k1 - r)``;
then ``y2(0) > 0`` keeps ``y2 > 0`` and ``h > 0``. For the ESf the filter uses
``r = 2 rho``: ``hdot(0) + 2 rho h(0) > 0`` suffices.
"""

import numpy as np
import pytest
from conftest import add_planar_arm, make_planar_arm
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from ptsf_drake.barriers import PlaneBarrier, PointBarrier
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule

RHO = 2.0
TIP = ControlPoint(frame="tip")
Q0 = np.array([1.2, 0.6])
H0 = 0.05  # m above the plane at the start


@pytest.mark.parametrize(
    "schedule",
    [
        ExponentialSchedule(rho=RHO),
        PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25, blend=2.5),
        PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25),
    ],
    ids=["esf", "ptsf-blend", "ptsf-hard"],
)
def test_rate_factors_the_row(schedule):
    eps = 1e-6
    for t in np.linspace(0.0, 5.9, 60):
        near_clip = isinstance(schedule, PrescribedTimeSchedule) and (
            abs(t - schedule.t_saturation) < 1e-3
        )
        if near_clip:
            continue  # dr/dt jumps there (hard clip)
        k1, k0 = schedule.gains(t)
        r = schedule.rate(t)
        lo = max(t - eps, 0.0)
        dr = (schedule.rate(t + eps) - schedule.rate(lo)) / (t + eps - lo)
        assert k0 == pytest.approx(dr + r * (k1 - r), rel=1e-5, abs=1e-6)


def _plane_and_start(hdot_over_h: float):
    """A plane H0 below the tip at Q0, and v(0) with hdot(0) = ratio h(0)."""
    plant = make_planar_arm()
    kin = RobotTerms(plant, [TIP]).Update(Q0, np.zeros(2), dynamics=False).points[0]
    plane = PlaneBarrier(normal=[0, 0, 1], offset_m=kin.p[2] - H0, name="floor")
    # The smallest v along the z row of J with J_z v = hdot_over_h * H0.
    Jz = kin.J[2]
    v0 = Jz * (hdot_over_h * H0) / (Jz @ Jz)
    return plant, plane, v0


def _closed_loop(plane, v0, schedule, duration_s=3.0):
    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(time_step=1e-3))
    add_planar_arm(plant)
    plant.Finalize()
    dut = builder.AddSystem(
        SafetyFilter(
            plant=make_planar_arm(),
            barriers=[PointBarrier(barrier=plane, point=TIP)],
            schedule=schedule,
        )
    )
    zero = builder.AddSystem(ConstantVectorSource(np.zeros(2)))  # gravity pulls
    builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
    builder.Connect(zero.get_output_port(), dut.get_nominal_torque_input_port())
    builder.Connect(dut.get_safe_torque_output_port(), plant.get_actuation_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ctx = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetPositions(ctx, Q0)
    plant.SetVelocities(ctx, v0)
    simulator.Initialize()
    terms = RobotTerms(make_planar_arm(), [TIP])
    h = []
    for t in np.arange(0.01, duration_s, 0.01):
        simulator.AdvanceTo(t)
        q = plant.GetPositions(ctx)
        p = terms.Update(q, np.zeros(2), dynamics=False).points[0].p
        h.append(plane.value(p))
    return np.array(h)


@pytest.mark.slow  # a 6-s run (5 s)
def test_esf_accepts_a_safe_start_the_ptsf_factorisation_refused():
    # hdot(0) = -1.5 rho h(0): hdot + rho h < 0 but hdot + 2 rho h > 0.
    _, plane, v0 = _plane_and_start(-1.5 * RHO)
    h = _closed_loop(plane, v0, ExponentialSchedule(rho=RHO))
    assert h.min() > 0.0  # the start was safe, and the run stays safe
    assert h.min() < 0.5 * H0  # the arm really went towards the plane


def test_esf_refuses_a_start_that_no_row_can_save():
    # hdot(0) = -2.5 rho h(0): hdot + 2 rho h < 0 (condition (13) violated).
    _, plane, v0 = _plane_and_start(-2.5 * RHO)
    with pytest.raises(ConfigurationError, match=r"condition \(13\)"):
        _closed_loop(plane, v0, ExponentialSchedule(rho=RHO), duration_s=0.02)
