"""The working-set QP (ptsf_drake/engine/qp.py) gives the full QP's answer.

On random scenes (rows of random directions, a few of them binding, the
nominal outside some) and sequences of ticks (the active set of one solve
starts the next), against one DAQP program given all the rows.
"""

import numpy as np
import pytest
from pydrake.solvers import DaqpSolver, MathematicalProgram, SolutionResult

from ptsf_drake.engine.qp import WorkingSetQP


def _full_qp(A, lb, nu_nom, torque=None):
    prog = MathematicalProgram()
    w = prog.NewContinuousVariables(A.shape[1])
    prog.AddQuadraticCost(np.eye(A.shape[1]), -nu_nom, w, is_convex=True)
    prog.AddLinearConstraint(A, lb, np.full(lb.size, np.inf), w)
    if torque is not None:
        prog.AddLinearConstraint(*torque, w)
    result = DaqpSolver().Solve(prog)
    if result.get_solution_result() != SolutionResult.kSolutionFound:
        return None
    return result.GetSolution(w)


def _scene(rng, m, n=7):
    """m rows ``A w >= lb`` satisfied by a point x0 (slack >= 0, some 0),
    scaled like a filter's rows (norms from 1e-2 to 1e2)."""
    A = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-2, 2, size=(m, 1))
    x0 = rng.normal(size=n)
    tight = rng.random(m) < min(0.2, 8.0 / m)
    slack = np.where(tight, 0.0, rng.exponential(4.0, size=m))
    return A, A @ x0 - slack * np.linalg.norm(A, axis=1), x0


@pytest.mark.parametrize("m", [3, 40, 441])
def test_the_working_set_solution_is_the_full_qps(m):
    rng = np.random.default_rng(m)
    qp = WorkingSetQP(7, m, DaqpSolver())
    several_rounds = partial = 0
    for _ in range(30):
        A, lb, x0 = _scene(rng, m)
        for _ in range(4):  # ticks: the same scene, the nominal moving on
            nu_nom = x0 + rng.normal(scale=rng.uniform(0.5, 10.0), size=7)
            if np.all(A @ nu_nom >= lb):
                continue
            got = qp.Solve(A, lb, nu_nom)
            want = _full_qp(A, lb, nu_nom)
            assert got.nu is not None and want is not None
            scale = 1.0 + np.abs(want).max()
            assert np.abs(got.nu - want).max() <= 1e-6 * scale
            # Feasible row by row, each to its own scale (a row with a small
            # bound is not excused by a large one elsewhere).
            slack = A @ got.nu - lb
            row_scale = 1.0 + np.abs(lb) + np.abs(A).sum(axis=1) * np.abs(got.nu).max()
            assert np.all(slack >= -1e-9 * row_scale), (slack / row_scale).min()
            assert got.rows_solved <= m
            several_rounds += got.rounds > 1
            partial += got.rows_solved < m
    if m > 3:  # a working set, and the loop that adds violated rows, exercised
        assert several_rounds > 0 and partial > 0


def test_torque_rows_are_always_given_and_infeasible_rows_fail():
    rng = np.random.default_rng(2)
    m, n = 60, 7
    qp = WorkingSetQP(n, m, DaqpSolver())
    for _ in range(20):
        A, lb, x0 = _scene(rng, m)
        nu_nom = x0 + rng.normal(scale=5.0, size=n)
        G = rng.normal(size=(n, n)) + 5 * np.eye(n)
        lo, hi = G @ nu_nom - 30.0, G @ nu_nom + 30.0
        want = _full_qp(A, lb, nu_nom, (G, lo, hi))
        got = qp.Solve(A, lb, nu_nom, box=(G, lo, hi))
        if want is None:
            assert got.nu is None
            continue
        assert np.abs(got.nu - want).max() <= 1e-6 * (1.0 + np.abs(want).max())
        tau = G @ got.nu
        assert np.all(tau >= lo - 1e-6 * (1 + abs(lo))) and np.all(
            tau <= hi + 1e-6 * (1 + abs(hi))
        )
    # Two opposite rows that cannot both hold: no solution.
    A = np.vstack([np.eye(n)[:1], -np.eye(n)[:1], rng.normal(size=(m - 2, n))])
    lb = np.r_[1.0, 1.0, np.full(m - 2, -1e3)]
    assert qp.Solve(A, lb, np.zeros(n)).nu is None


@pytest.mark.slow  # a whole-arm closed loop (3 s)
def test_a_whole_arm_filter_on_a_working_set_gives_the_full_qps_torque():
    """Closed loop of a 9-point arm among 20 spheres and a table (189 rows):
    every tick's tau_safe equals the tick computed with one program of all
    the rows (``reference_tick``), while the filter's solver was given only
    a working set on some ticks."""
    from ptsf_drake.barriers import PlaneBarrier, SphereBarrier, whole_arm_barriers
    from ptsf_drake.baxter.model import MakeBaxterPlant
    from ptsf_drake.baxter.scenario import Q_START
    from ptsf_drake.robot_terms import ControlPoint, RobotTerms
    from ptsf_drake.safety_filter import SafetyFilter
    from ptsf_drake.schedules import PrescribedTimeSchedule
    from ptsf_drake.testing import FilterHarness, reference_tick

    plant = MakeBaxterPlant()
    frames = ["right_upper_elbow", "right_lower_forearm", "right_hand"]
    points = [
        ControlPoint(frame=f, p_BQ_m=(0, 0, z)) for f in frames for z in (0, 0.06, 0.12)
    ]
    q0 = np.array(Q_START)
    qg = q0 + np.array([0.6, 0.5, -0.4, -0.6, 0.5, 0.4, -0.3])
    terms = RobotTerms(plant, points)
    path = []
    for s in np.linspace(0.0, 1.0, 30):
        terms.Update(q0 + s * (qg - q0), np.zeros(7), dynamics=False)
        path.append(terms.P.copy())
    start, path = path[0], np.concatenate(path)
    rng = np.random.default_rng(11)
    spheres = []
    while len(spheres) < 20:  # clear of the start, a few near the path
        c = rng.uniform(path.min(0) - 0.5, path.max(0) + 0.5)
        d0 = np.linalg.norm(start - c, axis=1).min()
        near = np.linalg.norm(path - c, axis=1).min() < 0.2
        if d0 > 0.2 and (near or len(spheres) >= 4):
            spheres.append(
                SphereBarrier(center_m=c, radius_m=0.05, name=f"s{len(spheres)}")
            )
    table = PlaneBarrier(offset_m=path[:, 2].min() - 0.1, name="table")
    barriers = whole_arm_barriers([*spheres, table], points, radii_m=[0.05] * 9)
    schedule = PrescribedTimeSchedule(T=10.0, c=2.0, mu2_max=1e3)
    sf = SafetyFilter(plant=plant, barriers=barriers, schedule=schedule)
    harness, context = FilterHarness(sf), plant.CreateDefaultContext()
    model = RobotTerms(plant)
    q, v, partial, m = q0.copy(), np.zeros(7), 0, len(barriers)
    for k in range(400):
        model.Update(q, v)
        tau_nom = model.bias + model.M @ (4.0 * (qg - q) - 4.0 * v)
        values = harness.Tick(1e-3 * k, q, v, tau_nom)
        diag = harness.diagnostics(values)
        tau = harness.safe_torque(values)
        if diag["qp_rounds"][0] > 0:
            ref = reference_tick(
                plant,
                context,
                barriers,
                schedule,
                1e-3 * k,
                q,
                v,
                tau_nom,
                solver=DaqpSolver(),
            )
            scale = 1.0 + np.abs(ref.tau_safe).max()
            assert np.abs(tau - ref.tau_safe).max() <= 1e-6 * scale
            partial += 0 < diag["rows_solved"][0] < m
        v = v + 1e-3 * np.linalg.solve(model.M, tau - model.bias)
        q = q + 1e-3 * v
    assert partial > 0


def test_a_bounding_box_after_a_general_one_gets_the_identity_back():
    """The box ``(None, lo, hi)`` (the velocity level's) changes only its
    bounds from solve to solve; after a box with a matrix G on the same
    program, the identity is restored: every solve equals the full QP's
    with the box ``I w`` in ``[lo, hi]``."""
    rng = np.random.default_rng(8)
    m, n = 6, 7  # every row given: one program for the boxes below
    qp = WorkingSetQP(n, m, DaqpSolver())
    for k in range(12):
        A, lb, x0 = _scene(rng, m)
        nu_nom = x0 + rng.normal(scale=3.0, size=n)
        if k % 3 == 1:
            G = rng.normal(size=(n, n)) + 5 * np.eye(n)
            box = (G, G @ x0 - 1.0, G @ x0 + 1.0)
        else:
            box = (None, x0 - rng.uniform(0.1, 1.0, n), x0 + rng.uniform(0.1, 1.0, n))
        G = np.eye(n) if box[0] is None else box[0]
        want = _full_qp(A, lb, nu_nom, (G, box[1], box[2]))
        got = qp.Solve(A, lb, nu_nom, box=box)
        assert want is not None and got.nu is not None
        assert np.abs(got.nu - want).max() <= 1e-6 * (1.0 + np.abs(want).max())
        z = G @ got.nu
        assert np.all(z >= box[1] - 1e-9) and np.all(z <= box[2] + 1e-9)
