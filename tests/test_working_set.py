"""The working-set QP (ptsf_drake/qp.py) gives the full QP's answer.

On random scenes (rows of random directions, a few of them binding, the
nominal outside some) and sequences of ticks (the active set of one solve
starts the next), against one DAQP program given all the rows.
"""

import numpy as np
import pytest
from pydrake.solvers import DaqpSolver, MathematicalProgram, SolutionResult

from ptsf_drake.qp import WorkingSetQP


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
    slack = np.where(tight, 0.0, rng.exponential(2.0, size=m))
    return A, A @ x0 - slack * np.linalg.norm(A, axis=1), x0


@pytest.mark.parametrize("m", [3, 40, 441])
def test_the_working_set_solution_is_the_full_qps(m):
    rng = np.random.default_rng(m)
    qp = WorkingSetQP(7, m, DaqpSolver())
    several_rounds = 0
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
            slack = A @ got.nu - lb
            assert slack.min() >= -1e-9 * (1.0 + np.abs(lb)).max()
            assert got.rows_solved <= m
            several_rounds += got.rounds > 1
    if m > 3:  # the loop that adds violated rows is exercised
        assert several_rounds > 0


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
        got = qp.Solve(A, lb, nu_nom, torque=(G, lo, hi))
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
