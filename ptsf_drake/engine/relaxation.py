"""The least-violation relaxation, one function over any box, for both levels.

When the QP fails and the level's fallback (eq. 29's feasible point, or the
stop ``v = 0``) does not meet every row, the engine commands the x (nu or v)
that violates the rows least. Each row's violation is measured as the
distance from x to its half-space, ``t_i = max(0, lb_i - b_i' x) / ||b_i||``
(the same whatever the scale of h):

1. ``t* = argmin ||t||^2`` over (x, t) s.t. ``b_i' x / ||b_i|| + t_i >=
   lb_i / ||b_i||``, ``t >= 0``, x in the box (``lo <= G x <= hi``: the
   torque limits of eq. 28, or the velocity limits and acceleration bound),
   and, when the fallback is in the box, ``t_i <=`` its violation: never
   worse than the fallback on any row. The cost is only semidefinite (x is
   free in it) and the rows may have lost rank: Clarabel (DAQP with proximal
   iterations reported success with rows violated by up to 3.5e-4 rad/s^2 on
   feasible QPs).
2. Among the x with those violations, the one closest to x_nom: the QP with
   each row relaxed by ``||b_i|| t*_i``, in the box, on DAQP with its primal
   tolerance below the relaxation's.

Both stages work on the normalised rows, with one tolerance in the same
units, ``tol_i = 1e-9 (1 + |lb_i| / ||b_i||)``: stage 2 loosens row i by it,
and the result may exceed the fallback's violation by at most ``2 tol_i``
(the loosening, and as much again for the solvers' accuracy). A violated row
with ``b_i = 0`` (no command changes it), a failed stage, or a result worse
than the fallback: None, and the engine keeps the fallback (status 2).
"""

import math
from dataclasses import dataclass

import numpy as np
from pydrake.solvers import (
    ClarabelSolver,
    DaqpSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    SolverOptions,
)

from ptsf_drake.engine.diagnostics import UNREACHABLE_ROW
from ptsf_drake.engine.qp import WorkingSetQP

RELAX_TOL = 1e-9
"""The relaxation's tolerance on a row's violation t_i, times ``1 + |lb_i| /
||b_i||``: stage 2's loosening and the final check's unit."""


@dataclass(slots=True)
class Box:
    """``lo <= G x <= hi``; G None is the identity (a bounding box)."""

    G: np.ndarray | None
    lo: np.ndarray
    hi: np.ndarray

    def rows(self, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(G, lo, hi)`` for a linear constraint."""
        return (eye if self.G is None else self.G), self.lo, self.hi

    def contains(self, x: np.ndarray, tol: float = 0.0) -> bool:
        """Is ``G x`` within the box widened by ``tol (1 + |bound|)``?"""
        z = x if self.G is None else self.G @ x
        lo, hi = self.lo, self.hi
        return bool(
            (z >= lo - tol * (1.0 + np.abs(lo))).all()
            and (z <= hi + tol * (1.0 + np.abs(hi))).all()
        )


class Relaxation:
    """Stage 1's program, built once per workspace (at its first relaxed
    tick); stage 2 solves the working-set QP's program of every row."""

    def __init__(self, qp: WorkingSetQP, boxed: bool):
        n, m = qp.n, qp.m
        self.qp = qp
        self.eye = np.eye(n)
        self.prog = MathematicalProgram()
        self.x = self.prog.NewContinuousVariables(n, "x")
        self.t = self.prog.NewContinuousVariables(m, "t")
        self.prog.AddQuadraticCost(np.eye(m), np.zeros(m), self.t, is_convex=True)
        self.A = np.zeros((m, n + m), order="F")
        self.A[:, n:] = np.eye(m)
        self.rows = self.prog.AddLinearConstraint(
            self.A, np.zeros(m), np.full(m, np.inf), np.concatenate([self.x, self.t])
        ).evaluator()
        self.caps = self.prog.AddBoundingBoxConstraint(
            np.zeros(m), np.full(m, np.inf), self.t
        ).evaluator()
        self.box = (
            self.prog.AddLinearConstraint(
                np.eye(n), np.full(n, -np.inf), np.full(n, np.inf), self.x
            ).evaluator()
            if boxed
            else None
        )
        self.solver = ClarabelSolver()
        self.result = MathematicalProgramResult()
        self.stage2_solver = DaqpSolver()
        self.stage2_options = SolverOptions()
        self.stage2_options.SetOption(DaqpSolver.id(), "primal_tol", RELAX_TOL / 10)
        self.stage2_result = MathematicalProgramResult()


def least_violation(
    work: Relaxation,
    A: np.ndarray,
    lb: np.ndarray,
    x_nom: np.ndarray,
    box: Box | None,
    fallback_slack: np.ndarray,
    fallback_in_box: bool,
) -> np.ndarray | None:
    """The relaxation (module docstring) of the rows ``A x >= lb``: its x, or
    None.

    Args:
        work: the programs (:class:`Relaxation`, with a box iff ``box``).
        A, lb: the rows, in the QP's variable.
        x_nom: the nominal command (the cost is ``||x - x_nom||^2``).
        box: the level's box, or None.
        fallback_slack: ``A x_f - lb`` of the level's fallback x_f.
        fallback_in_box: whether x_f is in the box: then no row may end up
            more violated than at x_f.
    """
    m, n = A.shape
    norms = np.sqrt(np.einsum("ij,ij->i", A, A))
    reachable = norms > UNREACHABLE_ROW
    if np.any(~reachable & (fallback_slack < -1e-9 * (1.0 + np.abs(lb)))):
        return None  # no command changes that row: keep the fallback
    scale = np.where(reachable, norms, 1.0)
    A_hat = np.where(reachable[:, None], A / scale[:, None], 0.0)
    lb_hat = np.where(reachable, lb / scale, -np.inf)
    tol = RELAX_TOL * (1.0 + np.abs(np.where(reachable, lb_hat, 0.0)))
    t_fallback = np.maximum(-fallback_slack, 0.0) / scale
    # Stage 1.
    work.A[:, :n] = A_hat
    work.rows.UpdateCoefficients(work.A, lb_hat, np.full(m, np.inf))
    work.caps.UpdateUpperBound(
        np.where(reachable & fallback_in_box, t_fallback, np.inf)
    )
    box_rows = None if box is None else box.rows(work.eye)
    if box_rows is not None:
        work.box.UpdateCoefficients(*box_rows)
    work.solver.Solve(work.prog, None, None, work.result)
    if work.result.get_solution_result() != SolutionResult.kSolutionFound:
        return None
    x1 = work.result.GetSolution(work.x)
    if box is not None and box.G is None:
        x1 = np.clip(x1, box.lo, box.hi)
    if not math.isfinite(x1.sum()):
        return None
    # Stage 2: the QP with each row relaxed by the violation stage 1 left (at
    # most the fallback's, which then keeps stage 2 feasible), plus tol.
    t1 = np.maximum(lb_hat - A_hat @ x1, 0.0)
    if fallback_in_box:
        t1 = np.minimum(t1, t_fallback)
    program = work.qp.program(m, box is not None)
    program.cost.UpdateCoefficients(-x_nom)
    program.rows.UpdateCoefficients(A_hat, lb_hat - t1 - tol, program.ub)
    if box is not None:
        program.SetBox(box.G, box.lo, box.hi)
    x = x1
    work.stage2_solver.Solve(
        program.prog, None, work.stage2_options, work.stage2_result
    )
    if work.stage2_result.get_solution_result() == SolutionResult.kSolutionFound:
        x2 = work.stage2_result.get_x_val()
        if math.isfinite(x2.sum()):
            x = np.clip(x2, box.lo, box.hi) if box is not None and box.G is None else x2
    # Never worse than the fallback on a row (when it is in the box) beyond
    # the loosening and as much again, and within the box.
    t = np.maximum(lb_hat - A_hat @ x, 0.0)
    if fallback_in_box and np.any(t > t_fallback + 2.0 * tol):
        return None
    if box is not None and box.G is not None and not box.contains(x, 1e-6):
        return None
    return x
