"""The optimized ticks compute what the straightforward formulas compute.

Reference: :func:`ptsf_drake.testing.reference_tick`, every term by its own plant
call, the rows by the generic ``Barrier.fill_row`` (value, gradient and Hessian
of the shape) and a new ``MathematicalProgram`` per tick, solved by a fresh
DAQP call. Compared on states of the paper's closed loop,
both where the QP changes the torque and where nu_nom is already safe.
"""

import numpy as np
import pytest
from pydrake.solvers import DaqpSolver
from pydrake.systems.framework import Context

from ptsf_drake.barriers import Barrier, PlaneBarrier, PointBarrier, SphereBarrier
from ptsf_drake.baxter.diagram import MakeStudyDiagram, make_nominal_schedule
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.nominal import PrescribedTimeController
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import QP_SOLVED, SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule
from ptsf_drake.tools.bench import FilterHarness, reference_tick

RTOL = 1e-8
"""Relative to the size of the compared quantity (two QP solves, two orders of
the same sums): round-off and the solver's tolerance, on any BLAS."""


def _assert_close(actual, desired):
    """``actual == desired`` to RTOL times the largest magnitude of ``desired``
    (or 1 when that is below 1)."""
    desired = np.asarray(desired, dtype=float)
    scale = max(1.0, float(np.max(np.abs(desired), initial=0.0)))
    np.testing.assert_allclose(actual, desired, rtol=0, atol=RTOL * scale)


@pytest.fixture(scope="module")
def paper_run():
    return simulate(Scenario())


@pytest.fixture(scope="module")
def states(paper_run):
    """Ticks of the paper run: 12 spread over the run plus the 6 with the
    largest torque change (the QP binding)."""
    log = paper_run
    spread = np.linspace(0, log.t.size - 1, 12).astype(int)
    binding = np.argsort(log.delta_tau_norm)[-6:]
    rows = np.unique(np.concatenate([spread, binding]))
    return [(log.t[k], log.q[k], log.v[k], log.tau_nominal[k]) for k in rows]


def _compare(sf: SafetyFilter, states, *, with_nu_nom: bool):
    plant = MakeBaxterPlant()
    context = plant.CreateDefaultContext()
    harness = FilterHarness(sf)
    sl = sf.diagnostics_slices()
    changed = 0
    for t, q, v, tau in states:
        ref = reference_tick(
            plant, context, sf.barriers, sf.schedule, t, q, v, tau, solver=DaqpSolver()
        )
        values = harness.Tick(t, q, v, tau, ref.nu_nom if with_nu_nom else None)
        diag = harness.diagnostics(values)
        _assert_close(harness.safe_torque(values), ref.tau_safe)
        _assert_close(diag["h"], ref.h)
        _assert_close(diag["hdot"], ref.hdot)
        np.testing.assert_array_equal(diag["active"] > 0.5, ref.active)
        _assert_close(diag["delta_tau_norm"], ref.delta_tau_norm)
        _assert_close(diag["sigma_min_J"], ref.sigma_min_J)
        np.testing.assert_allclose(diag["nominal_torque"], tau, atol=0)
        assert diag["qp_status"][0] == QP_SOLVED
        changed += ref.delta_tau_norm > 1e-3
        assert sl["h"].stop - sl["h"].start == len(sf.barriers)
    return changed


@pytest.mark.parametrize("with_nu_nom", [False, True])
def test_paper_filter_tick_matches_fresh_program(states, with_nu_nom):
    study = MakeStudyDiagram(Scenario())
    changed = _compare(study.safety_filter, states, with_nu_nom=with_nu_nom)
    # Both paths of the tick were exercised: the QP binding, and nu_nom safe.
    assert 0 < changed < len(states)


class _UserSphere(Barrier):
    """A user's shape: value, gradient, Hessian and distance only."""

    def __init__(self, center_m, radius_m):
        self.c, self.r, self.name = np.asarray(center_m), radius_m, "user"

    def value(self, p):
        return float((p - self.c) @ (p - self.c) - self.r**2)

    def gradient(self, p):
        return 2.0 * (p - self.c)

    def hessian(self, p):
        return 2.0 * np.eye(3)

    def distance(self, p):
        return float(np.linalg.norm(p - self.c) - self.r)


def test_many_points_and_esf_tick_matches_fresh_program(states):
    """Two points on one frame (one call for both), one on another frame
    (stacked J for sigma_min), spheres, planes and a barrier evaluated through
    its methods, the ESf's gains."""
    plant = MakeBaxterPlant()
    tool = ControlPoint(frame="right_tool")
    tool_side = ControlPoint(frame="right_tool", p_BQ_m=(0.0, 0.04, -0.02))
    forearm = ControlPoint(frame="right_lower_forearm", p_BQ_m=(0.0, 0.0, 0.05))
    sphere = SphereBarrier(center_m=(0.70, -0.42, 0.23), radius_m=0.15)
    table = PlaneBarrier(normal=(0.0, 0.0, 1.0), offset_m=-0.05)
    wall = PlaneBarrier(normal=(0.0, 1.0, 0.2), offset_m=-1.2)
    # A user's shape takes the generic row (its own value, gradient, Hessian).
    generic = _UserSphere(center_m=(0.55, -0.60, 0.12), radius_m=0.08)
    barriers = [
        PointBarrier(barrier=sphere, point=tool, name="s_tool"),
        PointBarrier(barrier=table, point=tool_side, name="t_side"),
        PointBarrier(barrier=sphere, point=forearm, name="s_forearm"),
        PointBarrier(barrier=wall, point=tool, name="w_tool"),
        PointBarrier(barrier=table, point=tool, name="t_tool"),
        PointBarrier(barrier=generic, point=forearm, name="g_forearm"),
    ]
    sf = SafetyFilter(
        plant=plant, barriers=barriers, schedule=ExponentialSchedule(rho=4.0)
    )
    changed = _compare(sf, states, with_nu_nom=False)
    assert changed > 0


def test_robot_terms_match_separate_plant_calls():
    """The bias by inverse dynamics equals C v - tau_g + D v, and points on a
    shared frame equal their separate calls."""
    from pydrake.multibody.tree import JacobianWrtVariable

    plant = MakeBaxterPlant()
    points = [
        ControlPoint(frame="right_tool"),
        ControlPoint(frame="right_hand", p_BQ_m=(0.1, 0.0, 0.05)),
        ControlPoint(frame="right_tool", p_BQ_m=(0.0, 0.02, -0.03)),
    ]
    terms = RobotTerms(plant, points)
    context = plant.CreateDefaultContext()
    world, kV = plant.world_frame(), JacobianWrtVariable.kV
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, v = rng.uniform(-1.5, 1.5, 7), rng.uniform(-2.0, 2.0, 7)
        terms.Update(q, v)
        plant.SetPositions(context, q)
        plant.SetVelocities(context, v)
        damping = v * 0.0
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.num_velocities():
                damping[joint.velocity_start()] = joint.default_damping_vector()[0]
        bias = (
            plant.CalcBiasTerm(context)
            - plant.CalcGravityGeneralizedForces(context)
            + damping * v
        )
        assert np.any(damping > 0)
        np.testing.assert_allclose(terms.M, plant.CalcMassMatrix(context), atol=1e-12)
        np.testing.assert_allclose(terms.bias, bias, atol=1e-10)
        vdot = rng.normal(size=7)
        tau = terms.InverseDynamicsFromState(np.concatenate([q, v]), vdot)
        np.testing.assert_allclose(tau, terms.M @ vdot + bias, atol=1e-10)
        for cp, kin in zip(points, terms.points, strict=True):
            frame = plant.GetFrameByName(cp.frame)
            p_BQ = np.reshape(cp.p_BQ_m, (3, 1))
            np.testing.assert_allclose(
                kin.p,
                plant.CalcPointsPositions(context, frame, p_BQ, world)[:, 0],
                atol=1e-12,
            )
            np.testing.assert_allclose(
                kin.J,
                plant.CalcJacobianTranslationalVelocity(
                    context, kV, frame, p_BQ, world, world
                ),
                atol=1e-12,
            )
            np.testing.assert_allclose(
                kin.Jdot_v,
                plant.CalcBiasTranslationalAcceleration(
                    context, kV, frame, p_BQ, world, world
                )[:, 0],
                atol=1e-12,
            )


def test_nominal_torque_is_computed_torque_of_its_acceleration(paper_run):
    """torque = M nu + C v + G + F with nu the acceleration output (eq. 1)."""
    study = MakeStudyDiagram(Scenario())
    nominal = study.nominal
    context: Context = nominal.CreateDefaultContext()
    terms = RobotTerms(study.controller_plant)
    log = paper_run
    for k in np.linspace(0, log.t.size - 1, 7).astype(int):
        context.SetTime(log.t[k])
        x = np.concatenate([log.q[k], log.v[k]])
        nominal.get_state_input_port().FixValue(context, x)
        nominal.GetInputPort("q_desired").FixValue(context, log.q_desired[k])
        nominal.GetInputPort("v_desired").FixValue(context, log.v_desired[k])
        nominal.GetInputPort("vdot_desired").FixValue(context, log.vdot_desired[k])
        nu = nominal.get_acceleration_output_port().Eval(context)
        expected_nu = nominal.CalcAcceleration(
            log.t[k],
            log.q[k],
            log.v[k],
            log.q_desired[k],
            log.v_desired[k],
            log.vdot_desired[k],
        )
        np.testing.assert_allclose(nu, expected_nu, atol=0)
        terms.Update(log.q[k], log.v[k])
        tau = nominal.get_torque_output_port().Eval(context)
        np.testing.assert_allclose(tau, terms.M @ nu + terms.bias, atol=1e-10)


def test_nominal_timing_is_recorded_only_when_asked(paper_run):
    """The study's controller records one entry per torque evaluation; a
    controller built without ``record_timing`` stores none and says so."""
    study = MakeStudyDiagram(Scenario())
    log = paper_run
    assert log.nominal_tick_durations_s.size >= log.t.size - 1
    np.testing.assert_allclose(
        sum(log.nominal_tick_phases_s.values()), log.nominal_tick_durations_s
    )
    quiet = PrescribedTimeController(
        plant=study.controller_plant, schedule=make_nominal_schedule(Scenario())
    )
    context = quiet.CreateDefaultContext()
    for read in (quiet.tick_durations_s, quiet.tick_phases_s):
        with pytest.raises(ConfigurationError, match="record_timing=True"):
            read(context)


def test_reference_ports_are_the_chain_rule_of_q():
    """v and vdot of the cached reference are dq/dt and d2q/dt2 (central
    differences), and the three ports agree with Evaluate."""
    sc = Scenario()
    ref = ParabolicReference(q_start=sc.q_start, q_apex=sc.q_apex, q_goal=sc.q_goal)
    context = ref.CreateDefaultContext()
    eps = 1e-4
    for t in (0.3, 1.7, 3.0, 4.4, 5.8):
        q_m, q_0, q_p = (ref.Evaluate(t + d)[0] for d in (-eps, 0.0, eps))
        _, v, vdot, jerk = ref.Evaluate(t)
        np.testing.assert_allclose(v, (q_p - q_m) / (2 * eps), atol=1e-6)
        np.testing.assert_allclose(vdot, (q_p - 2 * q_0 + q_m) / eps**2, atol=1e-4)
        a_m, a_p = ref.Evaluate(t - eps)[2], ref.Evaluate(t + eps)[2]
        np.testing.assert_allclose(jerk, (a_p - a_m) / (2 * eps), atol=1e-5)
        context.SetTime(t)
        np.testing.assert_array_equal(
            ref.get_q_desired_output_port().Eval(context), q_0
        )
        np.testing.assert_array_equal(ref.get_v_desired_output_port().Eval(context), v)
        np.testing.assert_array_equal(
            ref.get_vdot_desired_output_port().Eval(context), vdot
        )


class _BrokenSphere(SphereBarrier):
    """h is NaN: the rows are not finite (a subclass redefining h gets the
    generic row, not the sphere's closed form)."""

    def value(self, p):
        return float("nan")


def test_non_finite_rows_never_take_the_shortcut(states):
    """A NaN row must not pass as 'nu_nom is feasible' (NaN >= 0 is false, and
    the rows never reach the solver): the tick reports the eq. 29 fallback."""
    from ptsf_drake.safety_filter import QP_FAILED_UNCERTIFIED_FALLBACK

    broken = _BrokenSphere(center_m=(0.7, -0.42, 0.23), radius_m=0.15)
    sf = SafetyFilter(
        plant=MakeBaxterPlant(),
        barriers=[PointBarrier(barrier=broken, point=ControlPoint(frame="right_tool"))],
        schedule=ExponentialSchedule(rho=4.0),
    )
    harness = FilterHarness(sf)
    t, q, v, tau = states[0]
    values = harness.Tick(t, q, v, tau)
    diag = harness.diagnostics(values)
    assert diag["qp_status"][0] == QP_FAILED_UNCERTIFIED_FALLBACK
    assert diag["qp_failures"][0] == 1
    assert np.all(np.isfinite(harness.safe_torque(values)))
