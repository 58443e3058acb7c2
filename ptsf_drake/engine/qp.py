"""The filter's QP (eqs. 25-26) on a working set of its rows, with the exact answer.

``x_safe = argmin ||w - x_nom||^2  s.t.  A w >= lb`` (and, optionally, the
level's box ``lo <= G w <= hi``: eq. 28's torque limits, or the velocity
limits and acceleration bound) has hundreds of rows on a whole
arm among obstacles, of which a few bind. :class:`WorkingSetQP` gives the
solver only a working set W of them: the rows active at the last solve plus
the rows nu_nom violates; it solves, checks every row at the solution, adds
the violated ones to W and solves again, until none is violated. The last
solution meets every row and minimises the cost over a superset of the
feasible set, so it is the full QP's solution (the cost is strictly convex),
to the solver's tolerance. A failed solve (infeasible rows in W are
infeasible in the full set too; a solver error) fails the whole solve.

Up to :data:`ALL_ROWS` rows, or when W holds more than a quarter of them
(:data:`WORKING_SET_SHARE`), the solver is given every row: the same answer,
and a working set would not save time. The solver sees
one program per size of W, built on first use and cached
(DAQP through Drake needs a program of fixed size; a program of all m rows
with the rows outside W given ``lb = -inf`` costs as much as the full QP).
"""

import math
from dataclasses import dataclass

import numpy as np
from pydrake.solvers import (
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    SolverInterface,
)

VIOLATION_TOLERANCE = 1e-9
"""A row outside W is violated when its slack ``A_i w - lb_i`` is below
``-VIOLATION_TOLERANCE (1 + |lb_i|)``."""


ALL_ROWS = 8
"""Up to this many rows the solver is given them all (a working set saves
nothing on so few; the answer is the same)."""

WORKING_SET_SHARE = 4
"""W is given to the solver only while it holds at most 1/4 of the rows;
beyond, every row (measured on a 21-sphere arm, DAQP through Drake: the
solver's cost grows by about 0.1 us a row, while gathering W and checking
the rows costs more than that for a W of a third of 441 rows)."""


class _Program:
    """Eqs. 25-26 with k rows (and the box's rows when limited), built once."""

    def __init__(self, n: int, k: int, limited: bool):
        self.prog = MathematicalProgram()
        self.w = self.prog.NewContinuousVariables(n, "nu")
        self.prog.AddQuadraticCost(np.eye(n), np.zeros(n), self.w, is_convex=True)
        self.cost = self.prog.AddLinearCost(np.zeros(n), 0.0, self.w).evaluator()
        self.ub = np.full(k, np.inf)
        self.A = np.zeros((k, n), order="F")  # W's rows, gathered in place
        self.lb = np.zeros(k)
        self.rows = (
            self.prog.AddLinearConstraint(
                np.zeros((k, n)), np.zeros(k), self.ub, self.w
            ).evaluator()
            if k
            else None
        )
        self.box = (
            self.prog.AddLinearConstraint(
                np.eye(n), np.full(n, -np.inf), np.full(n, np.inf), self.w
            ).evaluator()
            if limited
            else None
        )
        self._box_identity = True  # the box's coefficients are the identity
        self.result = MathematicalProgramResult()

    def SetBox(self, G: np.ndarray | None, lo: np.ndarray, hi: np.ndarray) -> None:
        """The box's rows ``lo <= G w <= hi`` (G None: the identity, whose
        bounds alone change from tick to tick: cheaper than new
        coefficients, and the same constraint)."""
        if G is not None:
            self.box.UpdateCoefficients(G, lo, hi)
            self._box_identity = False
        elif self._box_identity:
            self.box.set_bounds(lo, hi)
        else:
            self.box.UpdateCoefficients(np.eye(lo.size), lo, hi)
            self._box_identity = True


@dataclass(slots=True)
class WorkingSetSolution:
    """What :meth:`WorkingSetQP.Solve` found."""

    nu: np.ndarray | None
    """The solution, or None when a solve failed or was not finite."""
    rows_solved: int
    """The rows given to the solver in the last round."""
    rounds: int
    """The solves needed (0: none)."""
    slack: np.ndarray | None
    """``A nu - lb`` of every row at the solution."""


class WorkingSetQP:
    """Eqs. 25-26 on a working set of the m rows of an n-dof filter.

    Args:
        n: the number of joints (variables).
        m: the number of rows.
        solver: the solver instance (e.g. ``DaqpSolver()``).
        tolerance: see :data:`VIOLATION_TOLERANCE`.
        active_tolerance: a row whose slack at the solution is below this
            times ``1 + |lb_i|`` is active: it starts the next solve's W.
    """

    def __init__(
        self,
        n: int,
        m: int,
        solver: SolverInterface,
        tolerance: float = VIOLATION_TOLERANCE,
        active_tolerance: float = 1e-6,
    ):
        self.n, self.m = n, m
        self.solver = solver
        self.tolerance = float(tolerance)
        self.active_tolerance = float(active_tolerance)
        self._programs: dict[tuple[int, bool], _Program] = {}
        self.active = np.zeros(m, dtype=bool)
        """The rows active at the last solution (the next solve's start)."""

    def __deepcopy__(self, memo):
        return WorkingSetQP(
            self.n, self.m, self.solver, self.tolerance, self.active_tolerance
        )

    def program(self, k: int, limited: bool) -> _Program:
        """The program of k rows (and the box when ``limited``), built on
        first use: ``program(m, limited)`` holds every row (the
        relaxation's stage 2 solves it)."""
        key = (k, limited)
        program = self._programs.get(key)
        if program is None:
            program = self._programs[key] = _Program(self.n, k, limited)
        return program

    def Solve(
        self,
        A: np.ndarray,
        lb: np.ndarray,
        nu_nom: np.ndarray,
        slack_nom: np.ndarray | None = None,
        box=None,
        active_threshold: np.ndarray | None = None,
    ) -> WorkingSetSolution:
        """``argmin ||w - nu_nom||^2 s.t. A w >= lb`` (and ``box``).

        Args:
            A, lb: the m rows.
            nu_nom: the nominal acceleration.
            slack_nom: ``A nu_nom - lb`` when already computed.
            box: optional ``(G, lo, hi)``: the rows ``lo <= G w <= hi``
                (G None: the identity), always given to the solver.
            active_threshold: per row, the slack below which it is active
                (default: ``active_tolerance (1 + |lb_i|)``).
        """
        if slack_nom is None:
            slack_nom = A @ nu_nom - lb
        limited = box is not None
        m = self.m
        # None: every row, one solve, nothing left to check.
        working = None if m <= ALL_ROWS else self.active | (slack_nom < 0.0)
        rounds = 0
        while True:
            k = m
            if working is not None:
                k = int(np.count_nonzero(working))
                if WORKING_SET_SHARE * k > m:  # all the rows cost about as much
                    working, k = None, m
            program = self.program(k, limited)
            program.cost.UpdateCoefficients(-nu_nom)
            if program.rows is not None:
                if working is None:
                    program.rows.UpdateCoefficients(A, lb, program.ub)
                else:
                    np.compress(working, A, axis=0, out=program.A)
                    np.compress(working, lb, out=program.lb)
                    program.rows.UpdateCoefficients(program.A, program.lb, program.ub)
            if limited:
                program.SetBox(*box)
            rounds += 1
            self.solver.Solve(program.prog, None, None, program.result)
            result = program.result
            if result.get_solution_result() != SolutionResult.kSolutionFound:
                return WorkingSetSolution(None, k, rounds, None)
            nu = result.get_x_val()
            if not math.isfinite(nu.sum()):
                return WorkingSetSolution(None, k, rounds, None)
            slack = A @ nu - lb
            if working is not None and slack.min() < 0.0:
                violated = (slack < -self.tolerance * (1.0 + np.abs(lb))) & ~working
                if violated.any():
                    working |= violated
                    continue
            if m > ALL_ROWS:  # the rows binding at nu start the next solve
                if active_threshold is None:
                    active_threshold = self.active_tolerance * (1.0 + np.abs(lb))
                self.active = slack <= active_threshold
            return WorkingSetSolution(nu, k, rounds, slack)
