"""The safety filter's math: the QP rows, minimal invasiveness, safety."""

import numpy as np
import pytest
from conftest import add_planar_arm
from pydrake.math import RollPitchYaw
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import ClarabelSolver, OsqpSolver
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput

from ptsf_drake.barriers import (
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    PlaneBarrier,
    PointBarrier,
    SphereBarrier,
)
from ptsf_drake.baxter.diagram import make_barriers, make_filter_schedule
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule
from ptsf_drake.testing import FilterHarness

TIP = ControlPoint(frame="tip")


def _h_along(terms, barrier, point_index, q, v, w, tau):
    """h(p(q(tau))) on the curve q(tau) = q + v tau + w tau^2 / 2."""
    qt = q + v * tau + 0.5 * w * tau * tau
    p = terms.Update(qt, np.zeros_like(q), dynamics=False).points[point_index].p
    return barrier.value(p)


def _check_row_against_finite_differences(
    plant, point, barrier, states, rng, t, schedule
):
    """The filter's row of ``barrier`` on ``point`` (CalcRows) against central
    differences of h along curves through each state."""
    dut = SafetyFilter(
        plant=plant,
        barriers=[PointBarrier(barrier=barrier, point=point)],
        schedule=schedule,
    )
    k1, k0 = schedule.gains(t)
    fd = RobotTerms(plant, [point])
    eps = 1e-4
    for q, v in states:
        A, a, h, hdot = (x[0] for x in dut.CalcRows(t, q, v))
        w = rng.normal(size=q.size)
        hp = _h_along(fd, barrier, 0, q, v, w, eps)
        hm = _h_along(fd, barrier, 0, q, v, w, -eps)
        h0 = _h_along(fd, barrier, 0, q, v, w, 0.0)
        hdot_fd = (hp - hm) / (2 * eps)
        hddot_fd = (hp - 2 * h0 + hm) / eps**2
        assert h == pytest.approx(h0, abs=1e-12)
        assert A @ v == pytest.approx(hdot_fd, rel=1e-6, abs=1e-8)
        assert hdot == pytest.approx(hdot_fd, rel=1e-6, abs=1e-8)
        # Eq. 16 in general form: hddot + k1 hdot + k0 h = b'w - a.
        lhs = hddot_fd + k1 * hdot_fd + k0 * h0
        assert A @ w - a == pytest.approx(lhs, rel=1e-4, abs=1e-5)


@pytest.fixture(scope="module")
def ptsf_log():
    return simulate(Scenario(filter="ptsf"))


def test_baxter_rows_match_finite_differences_along_the_run(ptsf_log, rng):
    """a_i, b_i of eqs. 23-24 for both of the paper's barriers, on states of a
    simulated PTSf run (while the filter acts)."""
    plant = MakeBaxterPlant()
    scenario = ptsf_log.scenario
    schedule = make_filter_schedule(scenario)
    ticks = np.flatnonzero(ptsf_log.delta_tau_norm > 0.05)[::300]
    assert ticks.size >= 5
    states = [(ptsf_log.q[k], ptsf_log.v[k]) for k in ticks]
    for pb in make_barriers(scenario):
        for k in ticks[:3]:
            _check_row_against_finite_differences(
                plant, pb.point, pb.barrier, states, rng, ptsf_log.t[k], schedule
            )


@pytest.mark.parametrize(
    "barrier",
    [
        SphereBarrier(center_m=[0.3, 0.0, 0.6], radius_m=0.1),
        PlaneBarrier(normal=[1.0, 0.0, 1.0], offset_m=0.2),
        BoxBarrier(
            center_m=[0.4, 0.0, 0.4],
            half_extents_m=[0.1, 0.2, 0.15],
            R_WB=RollPitchYaw(0.2, 0.4, -0.3).ToRotationMatrix(),
            clearance_m=0.02,
            smoothing_m=0.05,
        ),
        CapsuleBarrier(start_m=[0.2, -0.1, 0.3], end_m=[0.6, 0.1, 0.5], radius_m=0.08),
        CylinderBarrier(
            start_m=[0.5, -0.2, 0.0],
            end_m=[0.5, 0.2, 0.2],
            radius_m=0.1,
            smoothing_m=0.04,
        ),
    ],
    ids=lambda b: type(b).__name__,
)
def test_planar_rows_match_finite_differences(planar_arm, barrier):
    """Every shape's row on the planar arm's tip, for both schedules."""
    rng = np.random.default_rng(11)
    states = [(rng.uniform(-2, 2, 2), rng.normal(size=2)) for _ in range(10)]
    for t, schedule in (
        (1.0, ExponentialSchedule(rho=1.5)),
        (4.0, PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25)),
    ):
        _check_row_against_finite_differences(
            planar_arm, TIP, barrier, states, rng, t, schedule
        )


def _filter_output(dut, q, v, tau_nom, t=0.0):
    context = dut.CreateDefaultContext()
    context.SetTime(t)
    dut.get_state_input_port().FixValue(context, np.concatenate([q, v]))
    dut.get_nominal_torque_input_port().FixValue(context, tau_nom)
    simulator = Simulator(dut, context)
    simulator.Initialize()
    return (
        dut.get_safe_torque_output_port().Eval(context),
        dut.get_diagnostics_output_port().Eval(context),
        dut.diagnostics_slices(),
    )


def test_passes_the_nominal_torque_through_far_from_barriers(planar_arm, rng):
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=[
            PointBarrier(
                barrier=SphereBarrier(center_m=[5.0, 0.0, 5.0], radius_m=0.2),
                point=TIP,
            ),
            PointBarrier(barrier=PlaneBarrier(offset_m=-3.0), point=TIP),
        ],
        schedule=PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25),
    )
    terms = RobotTerms(planar_arm)
    for _ in range(5):
        q, v = rng.uniform(-1, 1, 2), rng.normal(scale=0.3, size=2)
        terms.Update(q, v, kinematics=False)
        tau_nom = terms.M @ rng.normal(scale=2.0, size=2) + terms.bias
        tau, diag, sl = _filter_output(dut, q, v, tau_nom)
        np.testing.assert_allclose(tau, tau_nom, atol=1e-9)
        assert diag[sl["delta_tau_norm"]][0] < 1e-9
        assert not diag[sl["active"]].any()
        assert diag[sl["qp_status"]][0] == 0


def test_modifies_the_torque_minimally_when_a_row_binds(planar_arm):
    """One active row: nu_safe is the projection of nu_nom onto b'nu = a."""
    plane = PlaneBarrier(normal=[0, 0, -1], offset_m=-0.95)  # keep tip below z=0.95
    dut = SafetyFilter(
        plant=planar_arm,
        barriers=[PointBarrier(barrier=plane, point=TIP)],
        schedule=ExponentialSchedule(rho=2.0),
    )
    q, v = np.array([0.2, 0.1]), np.array([-0.5, -0.3])
    terms = RobotTerms(planar_arm, [TIP]).Update(q, v)
    # A nominal that pushes the tip up hard.
    tau_nom = terms.bias + terms.M @ np.array([-30.0, -30.0])
    tau, diag, sl = _filter_output(dut, q, v, tau_nom)
    nu_nom = np.linalg.solve(terms.M, tau_nom - terms.bias)
    nu = np.linalg.solve(terms.M, tau - terms.bias)
    (b,), (a,), _, _ = dut.CalcRows(0.0, q, v)
    assert b @ nu_nom < a  # the nominal violates the row
    assert b @ nu == pytest.approx(a, abs=1e-6)  # the result sits on it
    expected = nu_nom + (a - b @ nu_nom) / (b @ b) * b
    np.testing.assert_allclose(nu, expected, atol=1e-6)
    assert diag[sl["active"]][0] == 1.0


def test_tick_timing_is_recorded_only_when_asked(planar_arm):
    """Timing changes no number; without ``record_timing`` the filter stores
    nothing per tick and says so; with it, one duration per tick, split into
    phases that sum to it, with a solver phase exactly when the QP ran."""
    barriers = [
        PointBarrier(barrier=PlaneBarrier(normal=[0, 0, -1], offset_m=-0.95), point=TIP)
    ]
    schedule = ExponentialSchedule(rho=2.0)
    quiet, timed = (
        FilterHarness(
            SafetyFilter(
                plant=planar_arm,
                barriers=barriers,
                schedule=schedule,
                record_timing=record,
            )
        )
        for record in (False, True)
    )
    q, v = np.array([0.2, 0.1]), np.array([-0.5, -0.3])
    changed = []
    for k, tau_nom in enumerate(([-40.0, -20.0], [40.0, 20.0]) * 3):
        a = quiet.Tick(0.01 * k, q, v, np.array(tau_nom))
        b = timed.Tick(0.01 * k, q, v, np.array(tau_nom))
        np.testing.assert_array_equal(quiet.safe_torque(a), timed.safe_torque(b))
        changed.append(timed.diagnostics(b)["delta_tau_norm"][0] > 0)
    for read in (quiet.tick_seconds, quiet.tick_phases):
        with pytest.raises(ConfigurationError, match="record_timing=True"):
            read()
    ticks, phases = timed.tick_seconds(), timed.tick_phases()
    assert ticks.size == 6 and np.all(ticks > 0)
    np.testing.assert_allclose(sum(phases.values()), ticks, rtol=1e-9)
    assert any(changed) and not all(changed)
    np.testing.assert_array_equal(phases["qp_solve"] > 0, changed)


@pytest.mark.parametrize("solver", [OsqpSolver(), ClarabelSolver()])
def test_an_explicit_solver_instance_gives_the_same_torque(planar_arm, solver):
    barriers = [
        PointBarrier(
            barrier=PlaneBarrier(normal=[0, 0, -1], offset_m=-0.95), point=TIP
        ),
        PointBarrier(
            barrier=SphereBarrier(center_m=[0.45, 0, 0.7], radius_m=0.1), point=TIP
        ),
    ]
    schedule = ExponentialSchedule(rho=2.0)
    q, v = np.array([0.2, 0.1]), np.array([-0.5, -0.3])
    tau_nom = np.array([-40.0, -20.0])
    ref, _, _ = _filter_output(
        SafetyFilter(plant=planar_arm, barriers=barriers, schedule=schedule),
        q,
        v,
        tau_nom,
    )
    other, _, _ = _filter_output(
        SafetyFilter(
            plant=planar_arm, barriers=barriers, schedule=schedule, solver=solver
        ),
        q,
        v,
        tau_nom,
    )
    assert np.linalg.norm(ref - tau_nom) > 1.0  # the filter acts here
    np.testing.assert_allclose(other, ref, atol=2e-3 * np.linalg.norm(ref))


class _PushController(LeafSystem):
    """Computed torque driving the planar arm's joints to a fixed target."""

    def __init__(self, plant, q_target):
        super().__init__()
        self._terms = RobotTerms(plant)
        self._q_target = np.asarray(q_target)
        self._state = self.DeclareVectorInputPort("state", 4)
        self.DeclareVectorOutputPort("torque", 2, self._Calc)

    def _Calc(self, context, output):
        x = self._state.Eval(context)
        q, v = x[:2], x[2:]
        terms = self._terms.Update(q, v, kinematics=False)
        nu = -25.0 * (q - self._q_target) - 10.0 * v
        output.SetFromVector(terms.M @ nu + terms.bias)


@pytest.mark.parametrize(
    "schedule",
    [
        PrescribedTimeSchedule(T=3.0, c=1.2, mu2_max=6.25, blend=2.5),
        ExponentialSchedule(rho=3.0),
    ],
    ids=["ptsf", "esf"],
)
def test_several_barriers_keep_the_planar_arm_safe(schedule):
    """A nominal controller aims through a ball, a wall and a floor; all three
    barriers hold (no penetration beyond 0.1 mm), two of them binding at once."""
    builder = DiagramBuilder()
    plant = builder.AddSystem(MultibodyPlant(time_step=1e-3))
    add_planar_arm(plant)
    plant.Finalize()
    model = MultibodyPlant(time_step=0.0)
    add_planar_arm(model)
    model.Finalize()
    shapes = [
        SphereBarrier(center_m=[0.60, 0.0, 0.74], radius_m=0.05, name="ball"),
        PlaneBarrier(normal=[0, 0, 1], offset_m=0.15, name="floor"),
        PlaneBarrier(normal=[-1, 0, 0], offset_m=-0.75, name="wall"),
    ]
    dut = builder.AddSystem(
        SafetyFilter(
            plant=model,
            barriers=[PointBarrier(barrier=s, point=TIP) for s in shapes],
            schedule=schedule,
        )
    )
    controller = builder.AddSystem(_PushController(model, q_target=[1.75, 0.2]))
    builder.Connect(plant.get_state_output_port(), controller.get_input_port())
    builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
    builder.Connect(controller.get_output_port(), dut.get_nominal_torque_input_port())
    builder.Connect(dut.get_safe_torque_output_port(), plant.get_actuation_input_port())
    log = LogVectorOutput(dut.get_diagnostics_output_port(), builder, 1e-3)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.SetPositions(plant.GetMyContextFromRoot(context), [0.3, 0.3])
    Simulator(diagram, context).AdvanceTo(3.0)
    data = log.FindLog(context).data().T
    sl = dut.diagnostics_slices()
    h = data[:, sl["h"]]
    # h of a plane is a distance; of the sphere, ||p-c||^2 - R^2 ~ 2 R d.
    distance = np.column_stack([h[:, 0] / (2 * 0.05), h[:, 1], h[:, 2]])
    assert distance.min() > -1e-4
    active = data[:, sl["active"]] > 0.5
    # The tip ends wedged between the ball and the wall: two rows bind at once.
    assert active[:, 0].any() and active[:, 2].any()
    assert (active.sum(axis=1) >= 2).any()
    assert data[-1, sl["qp_failures"]][0] == 0


@pytest.fixture(scope="module")
def low_gain_esf_log():
    return simulate(Scenario(filter="esf", rho=1.5))


def test_ptsf_reaches_the_table_at_T_where_low_gain_esf_cannot(
    ptsf_log, low_gain_esf_log
):
    from ptsf_drake.baxter.metrics import summarize

    ptsf, esf = summarize(ptsf_log), summarize(low_gain_esf_log)
    for s in (ptsf, esf):
        assert s["min_sphere_distance_m"] > -0.5e-3
        assert s["min_table_gap_m"] > -0.5e-3
        assert s["qp_failures"] == 0
    assert ptsf["final_table_gap_m"] < 2e-3
    assert ptsf["final_tool_error_m"] < 3e-3
    assert esf["final_table_gap_m"] > 5e-3


def test_row_values_agree_with_diagnostics(ptsf_log):
    """The logged h equals h recomputed from the logged q (log alignment)."""
    scenario = ptsf_log.scenario
    c = np.array(scenario.spheres[0].center_m)
    h_sphere = (
        np.sum((ptsf_log.p_tool - c) ** 2, axis=1) - scenario.spheres[0].radius_m ** 2
    )
    np.testing.assert_allclose(ptsf_log.h[:, 0], h_sphere, atol=1e-9)
    np.testing.assert_allclose(
        ptsf_log.h[:, 1], ptsf_log.p_tool[:, 2] - scenario.planes[0].offset_m, atol=1e-9
    )


def test_a_control_point_names_its_frame():
    """The library has no default frame: a control point says where it is."""
    with pytest.raises(TypeError, match="frame"):
        ControlPoint()
    assert ControlPoint(frame=TOOL_FRAME).p_BQ_m == (0.0, 0.0, 0.0)


def test_a_control_point_offset_is_p_BQ_m_and_the_old_keyword_warns():
    point = ControlPoint(frame=TOOL_FRAME, p_BQ_m=(0.0, 0.0, 0.1))
    with pytest.warns(DeprecationWarning, match="p_BQ_m"):
        old = ControlPoint(frame=TOOL_FRAME, p_BQ=(0.0, 0.0, 0.1))
    assert old == point and hash(old) == hash(point)
    assert ControlPoint(TOOL_FRAME, (0.0, 0.0, 0.1)) == point  # positional
    assert point.p_BQ == point.p_BQ_m == (0.0, 0.0, 0.1)  # the old attribute


def test_controller_clock_runs_one_period_behind_the_state(ptsf_log):
    """The timing documented in diagram.py: tau_nominal[k] is the nominal
    controller at the state of row k and the time t_k - period."""
    from ptsf_drake.baxter.diagram import make_nominal_schedule
    from ptsf_drake.reference import ParabolicReference

    sc = ptsf_log.scenario
    schedule = make_nominal_schedule(sc)
    reference = ParabolicReference(
        q_start=sc.q_start, q_apex=sc.q_apex, q_goal=sc.q_goal, duration_s=sc.duration_s
    )
    terms = RobotTerms(MakeBaxterPlant())
    for k in (500, 1500, 2500, 3500, 4500):
        q, v = ptsf_log.q[k], ptsf_log.v[k]
        terms.Update(q, v, kinematics=False)
        errors = []
        for t in (ptsf_log.t[k], ptsf_log.t[k] - sc.control_period_s):
            q_d, v_d, a_d, _ = reference.Evaluate(t)
            k1, k0 = schedule.gains(t)
            nu = a_d - k1 * (v - v_d) - k0 * (q - q_d)
            errors.append(
                np.abs(terms.M @ nu + terms.bias - ptsf_log.tau_nominal[k]).max()
            )
        # Round-off of the torques, against a real difference one tick away.
        tol = 1e-12 * (1.0 + np.abs(ptsf_log.tau_nominal[k]).max())
        assert errors[1] < tol and errors[0] > 1e3 * tol
