"""The filter's robustness options: the disturbance ports, the margin, and the
least-violation relaxation when the rows cannot all hold.

The ports: unconnected or zero, the filter and the controller are the
paper's, bit for bit; with the true disturbance d on them, the arm's real
acceleration meets every row. The margin: ``a_i + eps ||b_i||``, which holds
the row against any joint-acceleration error of norm at most eps. The
relaxation: on rows that really are infeasible (joint-limit rows mixed with a
Cartesian row, torque limits too small), the filter's nu minimises the
weighted violation (against a brute-force search and an independent
optimiser), respects the limits, and is never worse than eq. 29 on a row.
"""

import numpy as np
import pytest
from conftest import make_planar_arm
from pydrake.solvers import (
    ClarabelSolver,
    MathematicalProgram,
    SolutionResult,
    SolverOptions,
)
from scipy.optimize import linprog, minimize, nnls

from ptsf_drake.barriers import (
    Barrier,
    JointLimitBarrier,
    PlaneBarrier,
    PointBarrier,
    SphereBarrier,
    joint_limit_barriers,
)
from ptsf_drake.baxter.diagram import (
    actuator_torque_limits,
    make_barriers,
    make_filter_schedule,
)
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_START, Scenario
from ptsf_drake.baxter.whole_arm import ARM_POINTS
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.nominal import PrescribedTimeController
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import (
    QP_FAILED_UNCERTIFIED_FALLBACK,
    QP_RELAXED,
    QP_SOLVED,
    SafetyFilter,
)
from ptsf_drake.testing import FailingSolver, FilterHarness

SCHEDULE = make_filter_schedule(Scenario())
TOOL = ControlPoint(frame="right_tool")
TIP = ControlPoint(frame="tip")


@pytest.fixture(scope="module")
def baxter():
    return MakeBaxterPlant()


def _paper_rows():
    """The paper's sphere and table on the tool."""
    return make_barriers(Scenario())


def _tool_moving_down(plant, speed_m_s=0.3):
    """q = A (the tool 5 cm above the table), the tool moving down."""
    q = np.asarray(Q_START, dtype=float)
    terms = RobotTerms(plant, [TOOL]).Update(q, np.zeros(7), dynamics=False)
    J_z = terms.points[0].J[2]
    return q, -speed_m_s * J_z / (J_z @ J_z)


def _tick(dut, t, q, v, tau_nom, *, dhat=None):
    """One tick through the framework; returns (tau, diagnostics dict)."""
    context = dut.CreateDefaultContext()
    context.SetTime(t)
    dut.get_state_input_port().FixValue(context, np.concatenate([q, v]))
    dut.get_nominal_torque_input_port().FixValue(context, tau_nom)
    if dhat is not None:
        dut.get_disturbance_torque_input_port().FixValue(context, dhat)
    values = dut.EvalUniquePeriodicDiscreteUpdate(context)
    diag = values.get_vector(1).value()
    out = {k: diag[s].copy() for k, s in dut.diagnostics_slices().items()}
    return values.get_vector(0).value().copy(), out


def _real_acceleration(plant, q, v, tau, d=0.0):
    """vdot of ``M vdot + C v + G + F = B tau + d`` (the real arm)."""
    terms = RobotTerms(plant).Update(q, v, kinematics=False)
    return np.linalg.solve(terms.M, terms.actuation @ tau + d - terms.bias)


# ---- the disturbance ports ----------------------------------------------------


def test_zero_disturbance_on_the_filter_is_bit_identical_to_none(baxter, rng):
    """Eq. 27 with dhat = 0 (nominal_acceleration not connected) is today's."""
    dut = SafetyFilter(plant=baxter, barriers=_paper_rows(), schedule=SCHEDULE)
    q0, v0 = _tool_moving_down(baxter)
    for k in range(4):
        q = q0 + 0.02 * rng.normal(size=7)
        v = v0 * (k + 1) + 0.05 * rng.normal(size=7)
        tau_nom = 5.0 * rng.normal(size=7)
        tau_a, diag_a = _tick(dut, 1.0 + k, q, v, tau_nom)
        tau_b, diag_b = _tick(dut, 1.0 + k, q, v, tau_nom, dhat=np.zeros(7))
        assert np.array_equal(tau_a, tau_b)
        for key in diag_a:
            assert np.array_equal(diag_a[key], diag_b[key]), key
    assert diag_a["delta_tau_norm"][0] > 0  # some of these ticks did act


def _controller(plant):
    dut = PrescribedTimeController(plant=plant, schedule=SCHEDULE)
    reference = ParabolicReference(
        q_start=Scenario().q_start,
        q_apex=Scenario().q_apex,
        q_goal=Scenario().q_goal,
        duration_s=6.0,
    )
    return dut, reference


def test_the_controller_subtracts_the_estimate_and_is_unchanged_without_it(baxter, rng):
    dut, reference = _controller(baxter)
    for t in (0.5, 2.0, 4.5):
        q_d, v_d, vdot_d, _ = reference.Evaluate(t)
        x = np.concatenate([q_d + 0.01 * rng.normal(size=7), v_d])
        torques = []
        for dhat in (None, np.zeros(7), rng.normal(size=7)):
            context = dut.CreateDefaultContext()
            context.SetTime(t)
            dut.get_state_input_port().FixValue(context, x)
            dut.GetInputPort("q_desired").FixValue(context, q_d)
            dut.GetInputPort("v_desired").FixValue(context, v_d)
            dut.GetInputPort("vdot_desired").FixValue(context, vdot_d)
            if dhat is not None:
                dut.get_disturbance_torque_input_port().FixValue(context, dhat)
            torques.append(dut.get_torque_output_port().Eval(context).copy())
        assert np.array_equal(torques[0], torques[1])
        np.testing.assert_allclose(torques[2], torques[0] - dhat, atol=1e-12)


def test_with_the_true_disturbance_the_real_arm_meets_every_row(baxter, rng):
    """With dhat = d the real acceleration is the QP's nu (eq. 27 with dhat,
    eq. 28): every row holds for the real arm. Without it, the binding row
    fails by the disturbance's effect."""
    dut = SafetyFilter(plant=baxter, barriers=_paper_rows(), schedule=SCHEDULE)
    q, v = _tool_moving_down(baxter)
    # The weight of an unknown 0.3-kg payload at the tool: d = J' (0, 0, -m g).
    J = RobotTerms(baxter, [TOOL]).Update(q, v, dynamics=False).points[0].J
    d = J.T @ np.array([0.0, 0.0, -0.3 * 9.81])
    tau_nom = np.zeros(7)  # the arm would fall onto the table
    A, a, _, _ = dut.CalcRows(1.0, q, v)
    tau, diag = _tick(dut, 1.0, q, v, tau_nom, dhat=d)
    assert diag["qp_status"][0] == QP_SOLVED and diag["active"].any()
    slack = A @ _real_acceleration(baxter, q, v, tau, d) - a
    assert slack.min() >= -1e-7 * (1 + np.abs(a).max())
    tau_blind, _ = _tick(dut, 1.0, q, v, tau_nom)
    slack_blind = A @ _real_acceleration(baxter, q, v, tau_blind, d) - a
    assert slack_blind.min() < -0.1


def test_a_non_finite_disturbance_estimate_is_refused(baxter):
    from ptsf_drake.errors import NonFiniteSignalError

    dut = SafetyFilter(plant=baxter, barriers=_paper_rows(), schedule=SCHEDULE)
    q, v = _tool_moving_down(baxter)
    dhat = np.zeros(7)
    dhat[2] = np.nan
    with pytest.raises(NonFiniteSignalError, match="disturbance_torque"):
        _tick(dut, 1.0, q, v, np.zeros(7), dhat=dhat)


# ---- the margin ---------------------------------------------------------------


def test_the_margin_is_eps_times_each_rows_norm(baxter, rng):
    rows = [
        *_paper_rows(),
        JointLimitBarrier(joint="right_e1", side="lower", limit=-0.05),
    ]
    plain = SafetyFilter(plant=baxter, barriers=rows, schedule=SCHEDULE)
    eps = 0.07
    dut = SafetyFilter(
        plant=baxter, barriers=rows, schedule=SCHEDULE, margin_rad_s2=eps
    )
    for _ in range(3):
        q = np.asarray(Q_START) + 0.05 * rng.normal(size=7)
        v = rng.normal(size=7)
        A0, a0, h0, _ = plain.CalcRows(2.0, q, v)
        A, a, h, _ = dut.CalcRows(2.0, q, v)
        np.testing.assert_array_equal(A, A0)
        np.testing.assert_array_equal(h, h0)
        np.testing.assert_allclose(a - a0, eps * np.linalg.norm(A, axis=1), atol=1e-13)
        assert a[2] - a0[2] == pytest.approx(eps)  # a joint row: ||b|| = 1


def test_the_margin_on_many_rows_is_eps_times_each_rows_norm(baxter, rng):
    """More rows than the row-by-row path takes: the vectorized margin."""
    rows = [*_paper_rows(), *joint_limit_barriers(baxter)]
    assert len(rows) > 4
    plain = SafetyFilter(plant=baxter, barriers=rows, schedule=SCHEDULE)
    eps = 0.07
    dut = SafetyFilter(
        plant=baxter, barriers=rows, schedule=SCHEDULE, margin_rad_s2=eps
    )
    q = np.asarray(Q_START) + 0.05 * rng.normal(size=7)
    v = rng.normal(size=7)
    A0, a0, _, _ = plain.CalcRows(2.0, q, v)
    A, a, _, _ = dut.CalcRows(2.0, q, v)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_allclose(a - a0, eps * np.linalg.norm(A, axis=1), atol=1e-13)


def test_the_margin_holds_every_row_against_a_bounded_acceleration_error(baxter, rng):
    """b_i' (nu + delta) >= a_i (the unmargined row) for every ||delta|| <= eps."""
    eps = 0.5
    dut = SafetyFilter(
        plant=baxter, barriers=_paper_rows(), schedule=SCHEDULE, margin_rad_s2=eps
    )
    plain = SafetyFilter(plant=baxter, barriers=_paper_rows(), schedule=SCHEDULE)
    q, v = _tool_moving_down(baxter)
    tau, diag = _tick(dut, 1.0, q, v, np.zeros(7))
    assert diag["active"].any()
    nu = _real_acceleration(baxter, q, v, tau)
    A, a0, _, _ = plain.CalcRows(1.0, q, v)
    worst = -eps * A / np.linalg.norm(A, axis=1)[:, None]  # the worst delta per row
    for i in range(A.shape[0]):
        assert A[i] @ (nu + worst[i]) - a0[i] >= -1e-7
        for _ in range(20):
            delta = rng.normal(size=7)
            delta *= eps * rng.uniform() / np.linalg.norm(delta)
            assert A[i] @ (nu + delta) - a0[i] >= -1e-7
    # Without the margin the worst error breaks the binding row.
    tau0, _ = _tick(plain, 1.0, q, v, np.zeros(7))
    nu0 = _real_acceleration(baxter, q, v, tau0)
    binding = int(np.argmin(A @ nu0 - a0))
    assert A[binding] @ (nu0 + worst[binding]) - a0[binding] < -0.1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"margin_rad_s2": -0.1}, "margin_rad_s2=-0.1 must be"),
        ({"margin_rad_s2": float("nan")}, "margin_rad_s2=nan must be"),
        ({"margin_rad_s2": True}, "margin_rad_s2=True must be"),
        ({"torque_limits": ([-1.0] * 6, [1.0] * 6)}, "one per actuator"),
        ({"torque_limits": ([1.0] * 7, [1.0] * 7)}, "below its upper"),
        ({"torque_limits": ([float("nan")] * 7, [1.0] * 7)}, "NaN not"),
        ({"torque_limits": "50"}, "must be \\(lower, upper\\)"),
    ],
)
def test_bad_robustness_options_are_refused_naming_the_value(baxter, kwargs, message):
    with pytest.raises(ConfigurationError, match=message):
        SafetyFilter(plant=baxter, barriers=_paper_rows(), schedule=SCHEDULE, **kwargs)


# ---- the relaxation -----------------------------------------------------------


def _weighted_violation(A, a, nu):
    """sum_i (max(0, a_i - b_i' nu) / ||b_i||)^2: the relaxation's objective."""
    t = np.maximum(a - A @ nu, 0.0) / np.linalg.norm(A, axis=1)
    return float(t @ t)


def _squeezed_planar_arm():
    """The planar arm's tip 3.8 cm from a wall it moves towards, both joints
    closing on their guarded lower bounds: the joint rows need nu >= 9 rad/s^2
    on both joints, which drives the tip into the wall."""
    plant = make_planar_arm()
    q = np.array([0.41, -0.69])
    v = np.array([-2.75, -2.90])
    p = RobotTerms(plant, [TIP]).Update(q, v, dynamics=False).points[0].p
    n = np.array([-0.38, 0.0, 0.925])
    n /= np.linalg.norm(n)
    rows = [
        PointBarrier(
            barrier=PlaneBarrier(normal=n.tolist(), offset_m=float(n @ p) - 0.038),
            point=TIP,
            name="wall",
        ),
        JointLimitBarrier(joint="shoulder", side="lower", limit=0.41 - 0.094),
        JointLimitBarrier(joint="elbow", side="lower", limit=-0.69 - 0.084),
    ]
    return plant, rows, q, v


def _independent_qp(A, a, *, nu_nom=None, G=None, lo=None, hi=None):
    """min ||w - nu_nom||^2 s.t. A w >= a (and lo <= G w <= hi), by Clarabel."""
    n = A.shape[1]
    prog = MathematicalProgram()
    w = prog.NewContinuousVariables(n)
    prog.AddQuadraticCost(np.eye(n), -(np.zeros(n) if nu_nom is None else nu_nom), w)
    prog.AddLinearConstraint(A, a, np.full(a.size, np.inf), w)
    if G is not None:
        prog.AddLinearConstraint(G, lo, hi, w)
    options = SolverOptions()
    for name in ("tol_gap_abs", "tol_gap_rel", "tol_feas"):
        options.SetOption(ClarabelSolver.id(), name, 1e-12)  # default 1e-8
    result = ClarabelSolver().Solve(prog, None, options)
    return result.get_solution_result(), result.GetSolution(w)


def test_relaxation_of_joint_and_cartesian_rows_minimises_the_violation():
    plant, rows, q, v = _squeezed_planar_arm()
    dut = SafetyFilter(plant=plant, barriers=rows, schedule=SCHEDULE)
    A, a, h, _ = dut.CalcRows(1.0, q, v)
    assert np.all(h > 0)
    code, _ = _independent_qp(A, a)
    assert code == SolutionResult.kInfeasibleConstraints  # really infeasible
    terms = RobotTerms(plant).Update(q, v, kinematics=False)
    tau_nom = terms.bias.copy()  # nu_nom = 0
    tau, diag = _tick(dut, 1.0, q, v, tau_nom)
    assert diag["qp_status"][0] == QP_RELAXED
    nu = _real_acceleration(plant, q, v, tau)
    norms = np.linalg.norm(A, axis=1)
    t = np.maximum(a - A @ nu, 0) / norms
    # Eq. 29 (-k1 v - J+ Jdot v: not certified with joint rows mixed in)
    # meets the wall and the elbow's row but not the shoulder's.
    k1, _ = SCHEDULE.gains(1.0)
    kin = RobotTerms(plant, [TIP]).Update(q, v, dynamics=False).points[0]
    nu29 = -k1 * v - np.linalg.pinv(kin.J) @ kin.Jdot_v
    t29 = np.maximum(a - A @ nu29, 0) / norms
    assert t29[1] > 1.0 and t29[0] == 0.0
    assert np.all(t <= t29 + 1e-7)  # never worse than eq. 29 on a row
    # Against an independent minimisation of the same objective with the same
    # per-row bounds (t_i <= t_i of eq. 29), from several starts.
    caps = {"type": "ineq", "fun": lambda x: A @ x - a + norms * t29}
    best = min(
        (
            minimize(
                lambda x: _weighted_violation(A, a, x),
                x0,
                method="SLSQP",
                constraints=[caps],
                options={"ftol": 1e-14, "maxiter": 500},
            )
            for x0 in (np.zeros(2), nu29, np.array([-5.0, 20.0]))
        ),
        key=lambda r: r.fun,
    )
    assert best.fun > 1.0  # a real violation
    assert _weighted_violation(A, a, nu) == pytest.approx(best.fun, rel=1e-6)
    assert _weighted_violation(A, a, nu) < _weighted_violation(A, a, nu29)
    # Reported: the largest normalised violation of the commanded nu.
    assert diag["max_violation"][0] == pytest.approx(t.max(), rel=1e-9)
    # The nominal torque is not passed through.
    assert np.linalg.norm(tau - tau_nom) > 1.0


@pytest.mark.slow  # a brute-force search (6 s)
def test_relaxation_with_torque_limits_too_small_matches_a_brute_force_search():
    """The tip heading for a wall faster than 1 N m per joint can stop it."""
    plant = make_planar_arm()
    q, v = np.array([0.6, 0.5]), np.array([2.0, 1.0])
    terms = RobotTerms(plant, [TIP]).Update(q, v)
    p, J = terms.points[0].p, terms.points[0].J
    ahead = J @ v / np.linalg.norm(J @ v)
    rows = [
        PointBarrier(
            barrier=PlaneBarrier(normal=(-ahead).tolist(), offset_m=-ahead @ p - 0.02),
            point=TIP,
            name="ahead",
        ),
        PointBarrier(
            barrier=PlaneBarrier(normal=[0, 0, -1.0], offset_m=-p[2] - 0.05),
            point=TIP,
            name="roof",
        ),
    ]
    limit = 1.0
    dut = SafetyFilter(
        plant=plant,
        barriers=rows,
        schedule=SCHEDULE,
        torque_limits=([-limit] * 2, [limit] * 2),
    )
    tau_nom = terms.bias.copy()  # hold the velocity: nu_nom = 0
    tau, diag = _tick(dut, 1.0, q, v, tau_nom)
    assert diag["qp_status"][0] == QP_RELAXED
    assert np.all(np.abs(tau) <= limit)  # hard limits, exactly
    A, a, _, _ = dut.CalcRows(1.0, q, v)

    def objective(tau_):
        return _weighted_violation(A, a, _real_acceleration(plant, q, v, tau_))

    # Brute force over the torque box, then a bounded refinement of the best.
    grid = np.linspace(-limit, limit, 81)
    coarse = min((objective(np.array([x, y])), (x, y)) for x in grid for y in grid)
    fine = minimize(
        objective, np.array(coarse[1]), method="L-BFGS-B", bounds=[(-limit, limit)] * 2
    )
    assert fine.fun > 1.0
    assert objective(tau) <= min(coarse[0], fine.fun) * (1 + 1e-6)
    assert objective(tau) == pytest.approx(fine.fun, rel=1e-5)
    assert diag["torque_limits_active"][0] == 2


def test_relaxation_of_a_feasible_qp_is_the_qps_solution(baxter):
    """When the solver fails on rows that can hold but eq. 29 does not
    (joint-limit rows mixed with the Cartesian rows), the relaxation has zero
    violation and is eq. 25's solution (an independent QP solve)."""
    joints = [b.joint for b in joint_limit_barriers(baxter)][::2]
    for speed, gap in ((0.3, 0.02), (1.0, 0.05)):
        q, v = _tool_moving_down(baxter, speed)
        rows = _paper_rows() + [
            JointLimitBarrier(
                joint=name,
                side="lower" if v[j] < 0 else "upper",
                limit=float(q[j] - gap if v[j] < 0 else q[j] + gap),
            )
            for j, name in enumerate(joints)
        ]
        dut = SafetyFilter(
            plant=baxter, barriers=rows, schedule=SCHEDULE, solver=FailingSolver()
        )
        A, a, h, _ = dut.CalcRows(1.0, q, v)
        assert np.all(h > 0)
        tau, diag = _tick(dut, 1.0, q, v, np.zeros(7))
        assert diag["qp_status"][0] == QP_RELAXED
        nu = _real_acceleration(baxter, q, v, tau)
        nu_nom = _real_acceleration(baxter, q, v, np.zeros(7))
        code, nu_qp = _independent_qp(A, a, nu_nom=nu_nom)
        assert code == SolutionResult.kSolutionFound
        np.testing.assert_allclose(nu, nu_qp, atol=1e-5 * (1 + np.abs(nu_qp).max()))
        a_hat = a / np.linalg.norm(A, axis=1)  # the relaxation's tolerance
        assert diag["max_violation"][0] <= 2e-9 * (1.0 + np.abs(a_hat).max())


def test_rank_loss_keeps_eq29_and_reports_the_unreachable_row(baxter):
    """A violated row with b = 0 (test_faults.py's rank loss) cannot be
    relaxed: eq. 29 is kept (status 2) and the row is reported."""
    point = ControlPoint(frame="right_upper_shoulder", p_BQ_m=(0.1, 0.0, 0.0))
    q, v = np.zeros(7), np.zeros(7)
    v[0] = 1.0
    kin = RobotTerms(baxter, [point]).Update(q, v, dynamics=False).points[0]
    outward = -kin.Jdot_v / np.linalg.norm(kin.Jdot_v)
    plane = PlaneBarrier(normal=outward, offset_m=float(outward @ kin.p) - 0.01)
    dut = SafetyFilter(
        plant=baxter,
        barriers=[PointBarrier(barrier=plane, point=point, name="wall")],
        schedule=SCHEDULE,
    )
    _, diag = _tick(dut, 0.0, q, v, np.zeros(7))
    assert diag["qp_status"][0] == QP_FAILED_UNCERTIFIED_FALLBACK
    assert diag["unreachable_rows"][0] == 1


def test_a_whole_arm_tick_with_limits_too_small_stays_within_them(baxter):
    """Several control points and torque limits that cannot stop the arm in
    time: the relaxation (or eq. 29 clipped) commands torques within the
    limits in every tick, and reports its violation."""
    table = PlaneBarrier(offset_m=-0.05, name="table")
    rows = [
        PointBarrier(barrier=table, point=ControlPoint(p.frame, tuple(p.p_BQ_m)))
        for p in ARM_POINTS[:3]
    ]
    lo, hi = -np.full(7, 2.0), np.full(7, 2.0)
    dut = SafetyFilter(
        plant=baxter, barriers=rows, schedule=SCHEDULE, torque_limits=(lo, hi)
    )
    harness = FilterHarness(dut)
    statuses = set()
    for speed in (0.5, 1.0, 2.0):
        q, v = _tool_moving_down(baxter, speed)
        terms = RobotTerms(baxter).Update(q, v, kinematics=False)
        values = harness.Tick(1.0, q, v, np.clip(terms.bias, lo, hi))
        tau = harness.safe_torque(values)
        diag = harness.diagnostics(values)
        assert np.all(tau >= lo) and np.all(tau <= hi)
        statuses.add(int(diag["qp_status"][0]))
        if diag["qp_status"][0] == QP_RELAXED:
            assert diag["max_violation"][0] > 0
    assert QP_RELAXED in statuses


class _Scaled(Barrier):
    """``s h(p)``: the same safe set as h, in other units."""

    def __init__(self, inner, s):
        self.inner, self.s, self.name = inner, float(s), inner.name

    def value(self, p):
        return self.s * self.inner.value(p)

    def gradient(self, p):
        return self.s * self.inner.gradient(p)

    def hessian(self, p):
        return self.s * self.inner.hessian(p)

    def distance(self, p):
        return self.inner.distance(p)


@pytest.mark.parametrize("speed", [1.0, 8.0])
def test_relaxation_does_not_depend_on_the_units_of_h(speed):
    """A feasible QP whose solver fails, eq. 29 violating the shoulder's row:
    the relaxation is eq. 25's solution whether the wall's h is in m or in
    km, and whatever ``|a| / ||b||``. The tolerances it replaced (stage 2
    loosening row i by ``1e-9 (1 + |a_i|)``, the check allowing 1e-6 rad/s^2)
    refused it, and fell back to eq. 29 (status 2, 3151 rad/s^2 of violation
    at speed 8), where that loosening exceeded 1e-6 rad/s^2: on the km wall
    (``||b|| = 4e-4``: 2.5e-6 rad/s^2), and on the wall in m at speed 8
    (``a / ||b|| = 2337`` rad/s^2, as in a Baxter case with a = -154.3 and
    ||b|| = 0.1396)."""
    plant = make_planar_arm()
    q, v = np.array([0.41, -0.69]), speed * np.array([-2.75, -2.90])
    terms = RobotTerms(plant, [TIP]).Update(q, v)
    p, J = terms.points[0].p, terms.points[0].J
    n = np.array([-0.38, 0.0, 0.925]) / np.linalg.norm([-0.38, 0.0, 0.925])
    nu_nom = -50.0 * np.linalg.pinv(J) @ n  # into the wall
    tau_nom = terms.M @ nu_nom + terms.bias
    wall = PlaneBarrier(normal=n.tolist(), offset_m=float(n @ p) - 0.2, name="wall")
    shoulder = JointLimitBarrier(
        joint="shoulder", side="lower", limit=0.41 - 0.094 * speed
    )
    commanded = []
    for s in (1.0, 1e-3):
        rows = [PointBarrier(barrier=_Scaled(wall, s), point=TIP), shoulder]
        dut = SafetyFilter(
            plant=plant, barriers=rows, schedule=SCHEDULE, solver=FailingSolver()
        )
        A, a, _, _ = dut.CalcRows(1.0, q, v)
        assert A[0] @ nu_nom < a[0]  # nu_nom drives the tip into the wall
        tau, diag = _tick(dut, 1.0, q, v, tau_nom)
        assert diag["qp_status"][0] == QP_RELAXED
        nu = _real_acceleration(plant, q, v, tau)
        code, nu_qp = _independent_qp(A, a, nu_nom=nu_nom)
        assert code == SolutionResult.kSolutionFound
        scale = 1.0 + np.abs(nu_qp).max()
        np.testing.assert_allclose(nu, nu_qp, atol=1e-7 * scale)
        a_hat = a / np.linalg.norm(A, axis=1)
        assert diag["max_violation"][0] <= 2e-9 * (1.0 + np.abs(a_hat).max())
        commanded.append(nu)
    np.testing.assert_allclose(commanded[1], commanded[0], atol=1e-7 * scale)


def _baxter_rows_near(plant, q, v, gaps):
    """The sphere and a table on five arm points, and one limit per joint
    ``gaps`` ahead of q in the direction of v."""
    points = [ControlPoint(frame=p.frame, p_BQ_m=tuple(p.p_BQ_m)) for p in ARM_POINTS]
    shapes = (
        SphereBarrier(center_m=[0.7, -0.45, 0.5], radius_m=0.12, name="ball"),
        PlaneBarrier(offset_m=-0.3, name="table"),
    )
    joints = [b.joint for b in joint_limit_barriers(plant)][::2]
    return [
        PointBarrier(barrier=shape, point=point, name=f"{shape.name}{k}")
        for shape in shapes
        for k, point in enumerate(points)
    ] + [
        JointLimitBarrier(
            joint=name,
            side="lower" if v[j] < 0 else "upper",
            limit=float(q[j] - gaps[j] if v[j] < 0 else q[j] + gaps[j]),
        )
        for j, name in enumerate(joints)
    ]


def _feasible(A, a, G=None, lo=None, hi=None):
    """Do the rows (and torque rows lo <= G w <= hi) admit a nu? By a linear
    program (HiGHS): the largest s <= 1 with ``b_i' w - a_i >= s ||b_i||``."""
    n = A.shape[1]
    A_ub = np.hstack([-A, np.linalg.norm(A, axis=1)[:, None]])
    b_ub = -a
    if G is not None:
        zeros = np.zeros((G.shape[0], 1))
        A_ub = np.vstack([A_ub, np.hstack([G, zeros]), np.hstack([-G, zeros])])
        b_ub = np.concatenate([b_ub, hi, -lo])
    cost = np.r_[np.zeros(n), -1.0]
    result = linprog(
        cost, A_ub=A_ub, b_ub=b_ub, bounds=[(None, None)] * n + [(None, 1)]
    )
    assert result.status == 0
    return -result.fun >= 0.0


def _kkt_residual(nu, nu_nom, A, a, G=None, lo=None, hi=None):
    """How far nu is from eq. 25's stationarity: the least-squares residual of
    ``nu - nu_nom = sum_i lambda_i c_i``, lambda >= 0, over the constraints
    ``c_i' w >= d_i`` active at nu (the rows, and the torque rows as
    ``G_j w >= lo_j`` and ``-G_j w >= -hi_j``). With nu feasible, 0 proves nu
    optimal (KKT conditions of a convex QP)."""
    C, d = A, a
    if G is not None:
        C, d = np.vstack([A, G, -G]), np.concatenate([a, lo, -hi])
    norms = np.linalg.norm(C, axis=1)
    slack = (C @ nu - d) / norms
    active = slack <= 1e-6 * (1.0 + np.abs(d / norms))
    return nnls(C[active].T, nu - nu_nom)[1] if active.any() else 0.0


@pytest.mark.slow  # many random QPs (5 s)
def test_relaxation_of_feasible_qps_on_random_baxter_states(baxter):
    """Random states, joint-limit rows mixed with ten Cartesian rows, the
    solver failing every time: wherever the QP is feasible (decided by a
    linear program), the relaxation meets every row and is eq. 25's solution
    (its KKT conditions), with and without torque limits. With stage 1 on
    DAQP with proximal iterations, some of these kept a violation of 1e-4."""
    rng = np.random.default_rng(1)
    lo, hi = actuator_torque_limits(baxter)
    B = baxter.MakeActuationMatrix()
    relaxed = 0
    for _ in range(60):
        q = np.asarray(Q_START) + rng.uniform(-0.5, 0.5, 7)
        v = rng.normal(0.0, 1.0, 7)
        rows = _baxter_rows_near(baxter, q, v, rng.uniform(0.01, 0.3, 7))
        for limits in (None, (lo, hi)):
            dut = SafetyFilter(
                plant=baxter,
                barriers=rows,
                schedule=SCHEDULE,
                solver=FailingSolver(),
                torque_limits=limits,
            )
            A, a, h, _ = dut.CalcRows(1.0, q, v)
            if not np.all(h > 0):
                continue
            terms = RobotTerms(baxter).Update(q, v, kinematics=False)
            tau_nom = np.clip(terms.bias + rng.normal(0.0, 5.0, 7), lo, hi)
            nu_nom = np.linalg.solve(terms.M, B @ tau_nom - terms.bias)
            G = np.linalg.solve(B, terms.M)  # eq. 28's torque map
            box = (
                {}
                if limits is None
                else {
                    "G": G,
                    "lo": lo - tau_nom + G @ nu_nom,
                    "hi": hi - tau_nom + G @ nu_nom,
                }
            )
            if not _feasible(A, a, **box):
                continue
            tau, diag = _tick(dut, 1.0, q, v, tau_nom)
            if diag["qp_status"][0] != QP_RELAXED:
                continue  # eq. 29 held (status 1)
            relaxed += 1
            a_hat = a / np.linalg.norm(A, axis=1)
            assert diag["max_violation"][0] <= 2e-9 * (1.0 + np.abs(a_hat).max())
            nu = _real_acceleration(baxter, q, v, tau)
            assert _kkt_residual(nu, nu_nom, A, a, **box) <= 1e-9 * (
                1.0 + np.linalg.norm(nu - nu_nom)
            )
    assert relaxed > 50
