"""The filter engine: the safety filter's computation, with no diagram.

:class:`FilterEngine` holds what one tick of the filter computes (the math is
in ``safety_filter.py``'s module docstring, eqs. 22-29): the rows in blocks
(``barriers/blocks.py``) from the stacked kinematics of the control points,
the gains of the schedule (eq. 23 or 58) and the margin, the QP (eqs. 25-26)
on a working set of the rows (``qp.py``), the torque-limit rows, the feasible
point of eq. 29 and the least-violation relaxation when the QP fails, and the
diagnostics. :class:`~ptsf_drake.safety_filter.SafetyFilter` is the
LeafSystem around it (ports, parameters, state); a test or a user's own loop
calls the engine directly::

    engine = FilterEngine(plant=plant, barriers=barriers, schedule=schedule)
    result = engine.Solve(t, q, v, tau_nom)   # result.tau_safe, .status, .h, ...

Two layers, so that a filter of another relative degree reuses the first:

- rows and QP: :meth:`FilterEngine.FillRows` (``b_i' nu >= a_i``), the
  :class:`~ptsf_drake.qp.WorkingSetQP`, the relaxation; they know nothing
  of torques;
- relative degree 2 (torque control): eq. 27 (nu_nom from tau_nom, with M and
  the bias; ``M + h D`` for a discrete plant), eq. 28 (``tau = tau_nom +
  B^-1 M (nu - nu_nom)``, the torque limits as rows in w) and eq. 29 (``nu =
  -k1 v - J+ Jdot v``): ``_mass``, ``_nominal_acceleration``,
  ``_torque_map``, ``_fallback``.
"""

import math
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import (
    ClarabelSolver,
    DaqpSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    SolverInterface,
    SolverOptions,
)
from scipy.linalg import lapack

from ptsf_drake.barriers.blocks import RowSet, block_type_of, input_ports_of
from ptsf_drake.errors import ConfigurationError, NonFiniteSignalError
from ptsf_drake.qp import WorkingSetQP
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.schedules import GainSchedule

# Status codes reported in the diagnostics' ``qp_status`` entry.
QP_SOLVED = 0
QP_FAILED_FEASIBLE_FALLBACK = 1  # eq. 29 used, and it satisfies every row
QP_FAILED_UNCERTIFIED_FALLBACK = 2  # eq. 29 used, but some row is not met (a
# violated row with b = 0, non-finite rows, or the relaxation failed): no
# guarantee for this tick
QP_RELAXED = 3  # the QP failed and eq. 29 does not hold: the least-violation
# relaxation (module docstring); ``max_violation`` says by how much

_UNREACHABLE_ROW = 1e-9  # ||b_i|| below this: no acceleration changes the row
_RELAX_TOL = 1e-9  # the relaxation's tolerance on a row's violation t_i, times
# 1 + |a_i| / ||b_i|| (rad/s^2): stage 2's loosening and the final check's unit
_STAGE1_SOLVER = ClarabelSolver  # stage 1's cost is only semidefinite in w


_PHASES = ("robot_terms", "barrier_rows", "qp_update", "qp_solve", "output")


class _Workspace:
    """Per-context scratch: the controller-side model and the QP built once.

    The cost of eq. 25, ``1/2 w'w - nu_nom' w``, is a fixed quadratic cost
    plus a linear cost: a tick only updates the linear cost's vector (0.3 us
    against 1.6 us for the quadratic cost's ``UpdateCoefficients``).
    """

    def __init__(self, plant, points, n_rows, solver, record_timing, torque_limited):
        self.terms = RobotTerms(plant, points)
        n = self.terms.nv
        self.A = np.zeros((n_rows, n), order="F")
        self.lb = np.zeros(n_rows)
        self.ub = np.full(n_rows, np.inf)
        # The diagnostics vector of the tick, written in place (h, hdot, active
        # and nominal_torque are views into it) and copied out once.
        self.diag = np.zeros(FilterEngine._make_slices(n, n_rows)["_size"])
        sl = FilterEngine._make_slices(n, n_rows)
        self.h = self.diag[sl["h"]]
        self.hdot = self.diag[sl["hdot"]]
        self.active = self.diag[sl["active"]]
        self.nominal_torque = self.diag[sl["nominal_torque"]]
        self.tau = np.zeros(n)  # the tick's safe torque
        # The tick's nu, nu_nom and status (FilterEngine.Solve's result).
        self.last_nu = self.last_nu_nom = None
        self.last_status = QP_SOLVED
        self.active_threshold = np.zeros(n_rows)
        self.drift = np.zeros(n_rows)  # hddot at nu = 0 of every row (eq. 22)
        self.prog = MathematicalProgram()
        self.w = self.prog.NewContinuousVariables(n, "nu")
        self.prog.AddQuadraticCost(np.eye(n), np.zeros(n), self.w, is_convex=True)
        self.cost = self.prog.AddLinearCost(np.zeros(n), 0.0, self.w).evaluator()
        self.constraint = (
            self.prog.AddLinearConstraint(self.A, self.lb, self.ub, self.w).evaluator()
            if n_rows
            else None
        )  # eq. 26
        # With torque limits, the same program with their rows too, solved only
        # when the solution without them exceeds them.
        self.limited = _LimitedProgram(n, n_rows) if torque_limited else None
        self.relaxation = None  # the stage-1 program, built on first use
        self.solver = solver
        # Eqs. 25-26 on a working set of the rows (ptsf_drake/qp.py); the
        # programs above (all the rows) serve the relaxation.
        self.qp = WorkingSetQP(n, n_rows, solver)
        self.rows_solved = 0  # of the tick's last solve, and its solves
        self.rounds = 0
        self.result = MathematicalProgramResult()
        # With record_timing only (48 bytes a tick): the wall time of each tick,
        # and per tick its 5 phases (_PHASES), which sum to it.
        self.tick_seconds = array("d") if record_timing else None
        self.tick_phases = array("d") if record_timing else None
        self._args = (plant, points, n_rows, solver, record_timing, torque_limited)

    def __deepcopy__(self, memo):
        return _Workspace(*self._args)

    def RecordTick(self, start, t_terms, t_rows, t_qp, solve_s, mass_s):
        """With record_timing, the tick's seconds and its phases (_PHASES),
        from its clock readings and the seconds of the solver and of M."""
        if self.tick_seconds is None:
            return
        end = time.perf_counter()
        self.tick_seconds.append(end - start)
        self.tick_phases.extend(
            (
                t_terms - start + mass_s,  # M counts as a robot term
                t_rows - t_terms,
                t_qp - t_rows - solve_s - mass_s,
                solve_s,
                end - t_qp,
            )
        )


class _LimitedProgram:
    """Eqs. 25-26 with the torque rows ``lower <= tau_nom + B^-1 M (w -
    nu_nom) <= upper`` (eq. 28)."""

    def __init__(self, n, m):
        self.prog = MathematicalProgram()
        self.w = self.prog.NewContinuousVariables(n, "nu")
        self.prog.AddQuadraticCost(np.eye(n), np.zeros(n), self.w, is_convex=True)
        self.cost = self.prog.AddLinearCost(np.zeros(n), 0.0, self.w).evaluator()
        self.constraint = (
            self.prog.AddLinearConstraint(
                np.zeros((m, n)), np.zeros(m), np.full(m, np.inf), self.w
            ).evaluator()
            if m
            else None
        )
        self.torque = self.prog.AddLinearConstraint(
            np.eye(n), np.full(n, -np.inf), np.full(n, np.inf), self.w
        ).evaluator()
        self.result = MathematicalProgramResult()


class _Relaxation:
    """Stage 1 of the least-violation relaxation, built once per workspace.

    Variables (w, t): ``min 1/2 ||t||^2`` s.t. ``b_i' w / ||b_i|| + t_i >=
    a_i / ||b_i||``, ``0 <= t_i <= cap_i`` and the torque limits on w. The
    cost is only semidefinite (w is free in it), and the rows may have lost
    rank: Clarabel (DAQP with proximal iterations reported success with
    rows violated by up to 3.5e-4 rad/s^2 on feasible QPs). Stage 2 reuses
    the filter's own programs (eq. 25) on DAQP, its primal tolerance below
    the relaxation's.
    """

    def __init__(self, n, m, torque_limited):
        self.prog = MathematicalProgram()
        self.w = self.prog.NewContinuousVariables(n, "w")
        self.t = self.prog.NewContinuousVariables(m, "t")
        self.prog.AddQuadraticCost(np.eye(m), np.zeros(m), self.t, is_convex=True)
        self.A = np.zeros((m, n + m), order="F")
        self.A[:, n:] = np.eye(m)
        wt = np.concatenate([self.w, self.t])
        self.rows = self.prog.AddLinearConstraint(
            self.A, np.zeros(m), np.full(m, np.inf), wt
        ).evaluator()
        self.caps = self.prog.AddBoundingBoxConstraint(
            np.zeros(m), np.full(m, np.inf), self.t
        ).evaluator()
        self.torque = (
            self.prog.AddLinearConstraint(
                np.eye(n), np.full(n, -np.inf), np.full(n, np.inf), self.w
            ).evaluator()
            if torque_limited
            else None
        )
        self.solver = _STAGE1_SOLVER()
        self.result = MathematicalProgramResult()
        self.stage2_solver = DaqpSolver()
        self.stage2_options = SolverOptions()
        self.stage2_options.SetOption(DaqpSolver.id(), "primal_tol", _RELAX_TOL / 10)
        self.stage2_result = MathematicalProgramResult()


def _solution(solver, prog, result, options=None) -> np.ndarray | None:
    """Solves ``prog`` (whose only variables are w) into ``result``: its
    solution, or None if not found or not finite."""
    solver.Solve(prog, None, options, result)
    if result.get_solution_result() != SolutionResult.kSolutionFound:
        return None
    nu = result.get_x_val()
    if not math.isfinite(nu.sum()) and not np.all(np.isfinite(nu)):
        return None
    return nu


def _violations(A: np.ndarray, a: np.ndarray, slack: np.ndarray):
    """(max_i max(0, -slack_i) / ||b_i|| over the rows with b_i != 0, the
    number of violated rows with b_i = 0) of a tick's commanded nu."""
    if not slack.size or not math.isfinite(slack.sum()):
        return (math.nan if slack.size else 0.0), 0.0
    norms = np.sqrt(np.einsum("ij,ij->i", A, A))
    reachable = norms > _UNREACHABLE_ROW
    violation = np.maximum(-slack, 0.0)
    worst = violation[reachable] / norms[reachable]
    unreachable = ~reachable & (violation > 1e-9 * (1.0 + np.abs(a)))
    return (float(worst.max()) if worst.size else 0.0), float(unreachable.sum())


def _check_margin(margin) -> float:
    if not (
        isinstance(margin, int | float)
        and not isinstance(margin, bool)
        and math.isfinite(margin)
        and margin >= 0
    ):
        raise ConfigurationError(
            f"margin_rad_s2={margin!r} must be a finite number >= 0"
        )
    return float(margin)


def _check_damping_step(step, plant) -> float:
    """``implicit_damping_step_s`` checked (None: the plant's time step)."""
    if step is None:
        return float(plant.time_step())
    if isinstance(step, bool) or not (
        isinstance(step, int | float) and math.isfinite(step) and step >= 0
    ):
        raise ConfigurationError(
            f"implicit_damping_step_s={step!r} must be a finite number >= 0 "
            "(the discrete plant's time step in s; 0 for a continuous plant)"
        )
    return float(step)


def _check_torque_limits(limits, n_actuators: int):
    """``(lower, upper)`` as arrays, or (None, None) for no limits."""
    if limits is None:
        return None, None
    try:
        lower, upper = (np.array(x, dtype=float).reshape(-1) for x in limits)
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"torque_limits={limits!r} must be (lower, upper), each "
            f"{n_actuators} numbers"
        ) from None
    if lower.shape != (n_actuators,) or upper.shape != (n_actuators,):
        raise ConfigurationError(
            f"torque_limits={limits!r} must be (lower, upper), each "
            f"{n_actuators} numbers (one per actuator)"
        )
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower >= upper):
        raise ConfigurationError(
            f"torque_limits={limits!r}: each lower limit must be below its "
            "upper limit (+-inf allowed, NaN not)"
        )
    return lower, upper


def _input_sizes(items) -> dict[str, int]:
    """Every input port the rows read, once, with its size."""
    sizes: dict[str, int] = {}
    for item in items:
        for name, size in input_ports_of(item).items():
            if sizes.setdefault(name, size) != size:
                raise ConfigurationError(
                    f"the rows read input port {name!r} with sizes "
                    f"{sizes[name]} and {size}"
                )
    return sizes


def _solve_spd(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^-1 b for the (symmetric positive definite) mass matrix M.

    LAPACK's Cholesky solve (1 us) instead of ``np.linalg.solve`` (4 us);
    falls back to the LU solve if M is not numerically positive definite.
    """
    _, x, info = lapack.dposv(M, b)
    return x if info == 0 else np.linalg.solve(M, b)


_GAINS_BY_ROW = 8
"""Up to this many rows the gains and the margin are added row by row (fewer
numpy calls); beyond, in one vectorized pass."""


def _sigma_min(terms: RobotTerms) -> float:
    """The smallest singular value of the stacked control-point Jacobian
    (Assumption 1: J has full row rank), 0 when it has more rows than joints.

    LAPACK's singular values of J itself (``dgesdd``, 4 us for 3 x 7), not
    the eigenvalues of ``J J'``: their square root has an absolute error of
    about ``sqrt(eps) sigma_max`` near a rank loss, where J's own singular
    values are accurate to a few ``eps sigma_max``.
    """
    n_points = len(terms.P)
    if not n_points:  # joint-limit rows only: no Jacobian
        return math.nan
    if 3 * n_points > terms.nv:
        # More rows than joints: the stacked J cannot have full row rank.
        return 0.0
    J = terms.J.reshape(3 * n_points, terms.nv)
    singular, info = lapack.dgesdd(J, compute_uv=0)[1::2]
    if info != 0:
        return float(np.linalg.svd(J, compute_uv=False)[-1])
    return float(singular[-1])


@dataclass
class EngineResult:
    """One tick of :meth:`FilterEngine.Solve`."""

    tau_safe: np.ndarray
    """The safe torque (eq. 28)."""
    nu: np.ndarray | None
    """The commanded acceleration (nu_safe, eq. 29's, or the relaxation's;
    None for an engine without rows)."""
    nu_nom: np.ndarray | None
    """The nominal acceleration (eq. 27, or as given; None without rows)."""
    status: int
    """``QP_SOLVED`` (0), ``QP_FAILED_FEASIBLE_FALLBACK`` (1),
    ``QP_FAILED_UNCERTIFIED_FALLBACK`` (2) or ``QP_RELAXED`` (3)."""
    diagnostics: dict[str, np.ndarray]
    """Every entry of the filter's diagnostics vector, by name (``h``,
    ``hdot``, ``active``, ``rows_solved``, ``qp_rounds``, ...)."""

    @property
    def h(self) -> np.ndarray:
        return self.diagnostics["h"]

    @property
    def hdot(self) -> np.ndarray:
        return self.diagnostics["hdot"]

    @property
    def active(self) -> np.ndarray:
        return self.diagnostics["active"] > 0.5


class FilterEngine:
    """The PTSf / ESf tick as plain Python objects (module docstring).

    Args: those of :class:`~ptsf_drake.safety_filter.SafetyFilter` but the
    period (a tick is computed when asked).
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers: Sequence,
        schedule: GainSchedule,
        solver: SolverInterface | None = None,
        active_tolerance: float = 1e-6,
        record_timing: bool = False,
        margin_rad_s2: float = 0.0,
        torque_limits: tuple[Sequence[float], Sequence[float]] | None = None,
        implicit_damping_step_s: float | None = None,
    ):
        if not isinstance(schedule, GainSchedule):
            raise TypeError(
                f"schedule={schedule!r} must be a GainSchedule "
                "(PrescribedTimeSchedule or ExponentialSchedule)"
            )
        self._barriers = list(barriers)
        for item in self._barriers:
            block = block_type_of(item)  # TypeError for an object with no rows
            if block is not None and not block.second_order:
                label = getattr(item, "label", None) or repr(item)
                raise ConfigurationError(
                    f"{label}: its rows ({block.__name__}) give h and dh/dq only "
                    "(relative degree 1); the torque filter needs hddot (eq. 22, "
                    "the Hessian of h). Use it in a VelocitySafetyFilter, or "
                    "closed-form rows (scene_barriers without distance_queries)"
                )
        self._schedule = schedule
        self._tol = float(active_tolerance)
        self._record_timing = bool(record_timing)
        solver = solver if solver is not None else DaqpSolver()
        if not solver.available() or not solver.enabled():
            raise ConfigurationError(
                f"the QP solver {solver.solver_id().name()} "
                "is not available in this Drake build"
            )
        # The rows as built (a filter's context binds its own, bound to its
        # obstacle parameters: BindRows); the distinct control points they
        # need, in order of first use.
        self.input_sizes = _input_sizes(self._barriers)
        self.built_rows = RowSet(plant, self._barriers, self.input_sizes)
        self.points: list[ControlPoint] = self.built_rows.points
        # Robustness options (module docstring): the margin, the torque limits.
        self._margin = _check_margin(margin_rad_s2)
        self._tau_lo, self._tau_hi = _check_torque_limits(
            torque_limits, plant.num_actuated_dofs()
        )
        if self._tau_lo is not None:
            # Per actuator, as Python floats (the tick's checks on a few
            # actuators cost less as a loop than as numpy calls): the limits,
            # and where the "torque_limits_active" diagnostic counts one as hit.
            lo, hi, tol = self._tau_lo.tolist(), self._tau_hi.tolist(), active_tolerance
            self._limit_pairs = list(zip(lo, hi, strict=True))
            self._at_limit_pairs = [
                (lo_j + tol * (1.0 + abs(lo_j)), hi_j - tol * (1.0 + abs(hi_j)))
                for lo_j, hi_j in self._limit_pairs
            ]
        self.model_workspace = _Workspace(
            plant,
            self.points,
            len(self._barriers),
            solver,
            self._record_timing,
            self._tau_lo is not None,
        )
        n, m = self.model_workspace.terms.nv, len(self._barriers)
        self._n, self._m = n, m
        # h D of a discrete plant's implicit damping (safety_filter.py's module
        # docstring), or None: then eqs. 27-28 use M itself.
        h = _check_damping_step(implicit_damping_step_s, plant)
        hD = h * self.model_workspace.terms.damping
        self._implicit_damping = np.diag(hD) if hD.any() else None
        self.plant = plant
        self._actuation_is_identity = bool(
            np.array_equal(self.model_workspace.terms.actuation, np.eye(n))
        )
        self._slices = self._make_slices(n, m)
        sl = self._slices
        self._failures_index = sl["qp_failures"].start
        self._status_index = sl["qp_status"].start
        self._delta_index = sl["delta_tau_norm"].start
        self._sigma_index = sl["sigma_min_J"].start
        self._violation_index = sl["max_violation"].start
        self._unreachable_index = sl["unreachable_rows"].start
        self._limits_active_index = sl["torque_limits_active"].start
        self._rows_solved_index = sl["rows_solved"].start
        self._rounds_index = sl["qp_rounds"].start
        self._solve_workspace = None  # Solve's own, built on first use
        self._solve_rows = None

    # ---- what it was built with ------------------------------------------

    @property
    def barriers(self) -> list:
        return list(self._barriers)

    @property
    def schedule(self) -> GainSchedule:
        return self._schedule

    @property
    def num_rows(self) -> int:
        return self._m

    @property
    def margin_rad_s2(self) -> float:
        return self._margin

    @property
    def torque_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lower, upper)`` per actuator, or None."""
        if self._tau_lo is None:
            return None
        return self._tau_lo.copy(), self._tau_hi.copy()

    @property
    def record_timing(self) -> bool:
        return self._record_timing

    def diagnostics_slices(self) -> dict[str, slice]:
        """Where each named quantity sits in the diagnostics vector."""
        return {k: v for k, v in self._slices.items() if not k.startswith("_")}

    @property
    def diagnostics_size(self) -> int:
        return self._slices["_size"]

    def CreateWorkspace(self) -> "_Workspace":
        """Scratch for one run (a filter context holds one): the controller's
        model context, the rows' arrays, the programs, the timings."""
        return _Workspace(*self.model_workspace._args)

    def BindRows(self, items: Sequence | None = None) -> RowSet:
        """The rows of ``items`` (default: the barriers as built), e.g. the
        barriers with a context's obstacle parameters; their control points
        must be the built ones."""
        if items is None:
            return RowSet(self.plant, self._barriers, self.input_sizes)
        rows = RowSet(self.plant, items, self.input_sizes)
        if rows.points != self.points:
            raise ConfigurationError(
                "a barrier's with_parameters changed its control points"
            )
        return rows

    # ---- a tick --------------------------------------------------------------

    def CalcRows(self, t: float, q: np.ndarray, v: np.ndarray, rows: RowSet):
        """The QP rows at (t, q, v): (A, a, h, hdot), ``a`` with the margin,
        on a fresh model context."""
        terms = RobotTerms(self.plant, self.points).Update(q, v, dynamics=False)
        m, n = self._m, self._n
        out = SimpleNamespace(
            A=np.zeros((m, n)),
            lb=np.zeros(m),
            h=np.zeros(m),
            hdot=np.zeros(m),
            active_threshold=np.zeros(m),
            drift=np.zeros(m),
        )
        self._fill_rows(out, rows, terms, q, v, *self._schedule.gains(t))
        return out.A, out.lb, out.h, out.hdot

    def Tick(self, ws, rows, t, x, tau_nom, nu_nom=None, dhat=None, failures=0.0):
        """One tick into ``ws`` (a :meth:`CreateWorkspace`): ``ws.tau`` (the
        safe torque) and ``ws.diag`` (the diagnostics vector). ``rows``: a
        :class:`RowSet` (:meth:`BindRows`, its motion inputs filled) or a
        function returning it; ``failures``: the count before this tick."""
        if self._m == 0:
            self._HoldNominal(ws, tau_nom, failures)
            return
        clock = time.perf_counter
        start = clock()
        terms = ws.terms.UpdateFromState(x, dynamics=nu_nom is None)
        t_terms = clock()
        q, v = x[: self._n], x[self._n :]
        # The rows b_i' nu >= a_i (eqs. 22-24).
        k1, k0 = self._schedule.gains(t)
        self._fill_rows(ws, rows() if callable(rows) else rows, terms, q, v, k1, k0)
        t_rows = clock()
        # The nominal acceleration (eq. 27) unless given, then the QP (eqs.
        # 25-26), or nu_nom itself when it meets every row (and limit).
        if nu_nom is None:
            if callable(dhat):
                dhat = dhat()
            nu_nom = self._nominal_acceleration(terms, tau_nom, dhat)
        elif self._implicit_damping is not None:
            nu_nom = self._realized_nominal(terms, nu_nom)
        nu, tau, slack, solve_s, mass_s = self._solve_or_skip(
            ws, terms, nu_nom, tau_nom
        )
        t_qp = clock()
        # The feasible point (eq. 29) or the relaxation when the QP failed.
        status = QP_SOLVED
        if nu is None:
            nu, slack, status = self._fallback(ws, terms, v, k1, tau_nom, nu_nom)
            failures += 1
        # The safe torque (eq. 28) and the diagnostics.
        self._Output(ws, terms, tau_nom, nu, nu_nom, tau, slack, status, failures)
        ws.RecordTick(start, t_terms, t_rows, t_qp, solve_s, mass_s)
        ws.last_nu, ws.last_nu_nom, ws.last_status = nu, nu_nom, status

    def Solve(
        self,
        t: float,
        q: np.ndarray,
        v: np.ndarray,
        tau_nom: np.ndarray,
        *,
        nu_nom: np.ndarray | None = None,
        disturbance_torque: np.ndarray | None = None,
        motions: dict[str, np.ndarray] | None = None,
        failures: float = 0.0,
    ) -> EngineResult:
        """One tick at (t, q, v, tau_nom) with no diagram: the obstacles as
        built, the motion ``(c, cdot, cddot)`` of each moving obstacle in
        ``motions`` (by its port name ``"<name>_motion"`` or its name).

        Successive calls share one workspace: the QP's working set starts from
        the rows active at the previous call, as in a run.
        """
        ws = self._solve_workspace
        if ws is None:
            ws = self._solve_workspace = self.CreateWorkspace()
            self._solve_rows = self.BindRows()
        rows = self._solve_rows
        for name in rows.inputs:
            given = (motions or {}).get(name)
            if given is None:
                given = (motions or {}).get(name.removesuffix("_motion"))
            if given is None:
                raise ConfigurationError(
                    f"Solve needs the motion of moving obstacle {name!r} "
                    f"(motions={{{name!r}: (c, cdot, cddot)}})"
                )
            value = np.asarray(given, dtype=float).reshape(-1)
            if value.shape != rows.inputs[name].shape or not np.all(np.isfinite(value)):
                raise NonFiniteSignalError(
                    f"motion {name!r}={value.tolist()} must be "
                    f"{rows.inputs[name].size} finite numbers"
                )
            rows.inputs[name][:] = value
        x = np.concatenate([np.asarray(q, dtype=float), np.asarray(v, dtype=float)])
        tau_nom = np.asarray(tau_nom, dtype=float)
        self.Tick(ws, rows, float(t), x, tau_nom, nu_nom, disturbance_torque, failures)
        diag = ws.diag.copy()
        sl = self.diagnostics_slices()
        return EngineResult(
            tau_safe=ws.tau.copy(),
            nu=None if ws.last_nu is None else np.array(ws.last_nu, dtype=float),
            nu_nom=None if ws.last_nu_nom is None else np.array(ws.last_nu_nom),
            status=int(diag[sl["qp_status"]][0]),
            diagnostics={k: diag[s] for k, s in sl.items()},
        )

    def _HoldNominal(self, ws, tau_nom, failures):
        """A filter without barriers: tau_safe = tau_nom (clipped to the
        torque limits, if any)."""
        s = self._slices
        diag = ws.diag
        diag[:] = 0.0
        diag[s["nominal_torque"]] = tau_nom
        tau = tau_nom
        if self._tau_lo is not None:
            tau = np.clip(tau_nom, self._tau_lo, self._tau_hi)
            diag[s["torque_limits_active"]] = self._count_at_limits(tau)
        ws.tau[:] = tau
        diag[s["qp_failures"]] = failures

    @staticmethod
    def _make_slices(n, m):
        names = [
            ("h", m),
            ("hdot", m),
            ("active", m),
            ("qp_status", 1),
            ("qp_failures", 1),
            ("delta_tau_norm", 1),
            ("sigma_min_J", 1),
            ("nominal_torque", n),
            ("max_violation", 1),
            ("unreachable_rows", 1),
            ("torque_limits_active", 1),
            ("rows_solved", 1),
            ("qp_rounds", 1),
        ]
        slices, start = {}, 0
        for name, size in names:
            slices[name] = slice(start, start + size)
            start += size
        slices["_size"] = start
        return slices

    def _fill_rows(self, out, rows, terms, q, v, k1, k0):
        """Eqs. 22-24 (or 58): row i, ``A[i] nu >= lb[i]``, of every barrier.

        Into ``out`` (the workspace): each block of ``rows`` (a context's
        :class:`~ptsf_drake.barriers.blocks.RowSet`) writes its ``b_i``, h_i,
        hdot_i and hddot_drift_i from the stacked kinematics ``terms``; then
        the gains, the same for all rows, and the margin, in one pass.
        """
        A, h, hdot, drift = out.A, out.h, out.hdot, out.drift
        rows.fill(terms, q, v, A, h, hdot, drift)
        lb, threshold, tol, margin = (
            out.lb,
            out.active_threshold,
            self._tol,
            self._margin,
        )
        if lb.size <= _GAINS_BY_ROW:  # fewer numpy calls: Python floats
            for i, (d_i, hdot_i, h_i) in enumerate(
                zip(drift.tolist(), hdot.tolist(), h.tolist(), strict=True)
            ):
                a = -d_i - (k1 * hdot_i + k0 * h_i)  # eq. 23 (PTSf) or eq. 58 (ESf)
                if margin:
                    b = A[i]
                    a_lb = a + margin * math.sqrt(b @ b)
                else:
                    a_lb = a
                lb[i] = a_lb
                threshold[i] = tol * (1.0 + abs(a))  # of the "active" diagnostic
            return
        a = -drift - (k1 * hdot + k0 * h)  # eq. 23 (PTSf) or eq. 58 (ESf)
        if margin:  # a_i + eps ||b_i|| (module docstring)
            np.add(a, margin * np.sqrt(np.einsum("ij,ij->i", A, A)), out=lb)
        else:
            lb[:] = a
        np.multiply(tol, 1.0 + np.abs(a), out=threshold)

    def _mass(self, terms):
        """M, or ``M + h D`` for a discrete plant's implicit damping (the
        module docstring): the map from acceleration to force of eqs. 27-28."""
        if self._implicit_damping is None:
            return terms.M
        return terms.M + self._implicit_damping

    def _nominal_acceleration(self, terms, tau_nom, dhat=None):
        """Eq. 27, ``nu_nom = M^-1 (B tau_nom - C v - G - F [+ dhat])`` (M + h D
        for a discrete plant)."""
        tau_gen = tau_nom if self._actuation_is_identity else terms.actuation @ tau_nom
        if dhat is None:
            return _solve_spd(self._mass(terms), tau_gen - terms.bias)
        return _solve_spd(self._mass(terms), tau_gen - terms.bias + dhat)

    def _realized_nominal(self, terms, nu_nom):
        """The acceleration a discrete plant realises from the tau_nom of a
        given nu_nom, ``B tau_nom - C v - G - F = M nu_nom`` (the input's
        contract): ``(M + h D)^-1 M nu_nom`` (eq. 27, module docstring)."""
        if not terms.has_mass_matrix:
            terms.UpdateMassMatrix()
        return _solve_spd(self._mass(terms), terms.M @ nu_nom)

    def _torque_map(self, terms):
        """``B^-1 M``: the torque of an acceleration change (eq. 28; M + h D
        for a discrete plant)."""
        if self._actuation_is_identity:
            return self._mass(terms)
        return terms.actuation_inverse @ self._mass(terms)

    def _within_limits(self, tau, tol=0.0):
        """Is ``tau`` within the torque limits (each widened by ``tol (1 +
        |limit|)``)? True without limits."""
        lo, hi = self._tau_lo, self._tau_hi
        if lo is None:
            return True
        if tol:
            return bool(
                (tau >= lo - tol * (1.0 + np.abs(lo))).all()
                and (tau <= hi + tol * (1.0 + np.abs(hi))).all()
            )
        for t, (lo_j, hi_j) in zip(tau.tolist(), self._limit_pairs, strict=True):
            if not lo_j <= t <= hi_j:  # NaN included
                return False
        return True

    def _update_torque_rows(self, constraint, G, tau_nom, nu_nom):
        """``lower - tau_nom + G nu_nom <= G w <= upper - tau_nom + G nu_nom``."""
        c = G @ nu_nom - tau_nom
        constraint.UpdateCoefficients(G, self._tau_lo + c, self._tau_hi + c)

    def _solve_or_skip(self, ws, terms, nu_nom, tau_nom):
        """Eqs. 25-26: nu_safe, nu_nom itself when it meets every row (and
        tau_nom every torque limit), or None when the QP fails; returns (nu,
        its eq. 28 torque when the limits' check computed it (else None),
        slack A nu - a, solver seconds, seconds computing M)."""
        A, a = ws.A, ws.lb
        ws.rows_solved = ws.rounds = 0
        slack = A @ nu_nom - a
        # Rows and nu_nom finite (a finite sum proves it); non-finite rows are
        # not given to the solver (the eq. 29 fallback handles them).
        finite = math.isfinite(slack.sum()) or (
            bool(np.isfinite(A).all() and np.isfinite(a).all())
            and bool(np.isfinite(nu_nom).all())
        )
        if not finite:
            return None, None, slack, 0.0, 0.0
        if slack.min() >= 0.0 and self._within_limits(tau_nom):
            # nu_nom meets every row: it is the QP's solution (the cost's
            # unconstrained minimiser is feasible), tau_safe = tau_nom.
            return nu_nom, tau_nom, slack, 0.0, 0.0
        clock = time.perf_counter
        mass_s = 0.0
        if not terms.has_mass_matrix:  # eq. 28 needs M
            t_mass = clock()
            terms.UpdateMassMatrix()
            mass_s = clock() - t_mass
        t_solve = clock()
        nu, tau, nu_slack = nu_nom, None, slack
        if slack.min() < 0.0:  # eqs. 25-26, on a working set of the rows
            solution = ws.qp.Solve(
                A, a, nu_nom, slack, active_threshold=ws.active_threshold
            )
            nu, nu_slack = solution.nu, solution.slack
            ws.rows_solved, ws.rounds = solution.rows_solved, solution.rounds
        if nu is not None and self._tau_lo is not None:
            # The limits' rows too, if that solution (or nu_nom) exceeds them.
            G = self._torque_map(terms)
            tau = tau_nom + G @ (nu - nu_nom)  # eq. 28
            if not self._within_limits(tau):
                solution = self._solve_limited(ws, G, a, tau_nom, nu_nom)
                nu, nu_slack, tau = solution.nu, solution.slack, None
        solve_s = clock() - t_solve
        return nu, tau, nu_slack, solve_s, mass_s

    def _solve_limited(self, ws, G, lb, tau_nom, nu_nom):
        """Eqs. 25-26 with the rows ``A w >= lb`` (a working set of them) and
        the torque limits: the :class:`~ptsf_drake.qp.WorkingSetSolution`."""
        c = G @ nu_nom - tau_nom
        solution = ws.qp.Solve(
            ws.A,
            lb,
            nu_nom,
            torque=(G, self._tau_lo + c, self._tau_hi + c),
            active_threshold=ws.active_threshold,
        )
        ws.rows_solved = solution.rows_solved
        ws.rounds += solution.rounds
        return solution

    def _fallback(self, ws, terms, v, k1, tau_nom, nu_nom):
        """Eq. 29 with the stacked Jacobian where it meets every row and
        limit, else the relaxation: returns (nu, slack, status)."""
        if not terms.has_mass_matrix:  # eq. 28 needs M
            terms.UpdateMassMatrix()
        A, a = ws.A, ws.lb
        if len(terms.P):
            J = terms.J.reshape(-1, terms.nv)
            Jdot_v = terms.Jdot_v.reshape(-1)
            nu = -k1 * v - np.linalg.pinv(J) @ Jdot_v
        else:  # joint-limit rows only: b' nu - a = k0 h >= 0 exactly
            nu = -k1 * v
        slack = A @ nu - a
        within = self._tau_lo is None or self._within_limits(
            tau_nom + self._torque_map(terms) @ (nu - nu_nom), 1e-9
        )
        if within and bool(np.all(slack >= -1e-9 * (1.0 + np.abs(a)))):
            return nu, slack, QP_FAILED_FEASIBLE_FALLBACK
        if math.isfinite(slack.sum()) and math.isfinite(nu_nom.sum()):
            relaxed = self._relax(ws, terms, tau_nom, nu_nom, slack, within)
            if relaxed is not None:
                return relaxed, A @ relaxed - a, QP_RELAXED
        return nu, slack, QP_FAILED_UNCERTIFIED_FALLBACK

    def _relax(self, ws, terms, tau_nom, nu_nom, slack29, eq29_within_limits):
        """The least-violation relaxation (module docstring): its nu, or None
        (a violated row with b = 0, a failed solve, or worse than eq. 29 on
        a row)."""
        A, a = ws.A, ws.lb
        m, n = A.shape
        norms = np.sqrt(np.einsum("ij,ij->i", A, A))
        reachable = norms > _UNREACHABLE_ROW
        if np.any(~reachable & (slack29 < -1e-9 * (1.0 + np.abs(a)))):
            return None  # no acceleration changes that row: keep eq. 29
        scale = np.where(reachable, norms, 1.0)
        # The rows normalised (b_i' w / ||b_i|| >= a_i / ||b_i||: the
        # violation in rad/s^2) and the one tolerance of the relaxation, in
        # the same units.
        A_hat = relax_A = np.where(reachable[:, None], A / scale[:, None], 0.0)
        a_hat = np.where(reachable, a / scale, -np.inf)
        tol = _RELAX_TOL * (1.0 + np.abs(np.where(reachable, a_hat, 0.0)))
        # Eq. 29's violations: the caps of stage 1 when it meets the limits.
        t29 = np.maximum(-slack29, 0.0) / scale
        caps = t29 if eq29_within_limits else np.full(m, np.inf)
        relax = ws.relaxation
        if relax is None:
            relax = ws.relaxation = _Relaxation(n, m, self._tau_lo is not None)
        relax.A[:, :n] = relax_A
        relax.rows.UpdateCoefficients(relax.A, a_hat, np.full(m, np.inf))
        relax.caps.UpdateLowerBound(np.zeros(m))
        relax.caps.UpdateUpperBound(np.where(reachable, caps, np.inf))
        G = self._torque_map(terms) if self._tau_lo is not None else None
        if G is not None:
            self._update_torque_rows(relax.torque, G, tau_nom, nu_nom)
        relax.solver.Solve(relax.prog, None, None, relax.result)
        if relax.result.get_solution_result() != SolutionResult.kSolutionFound:
            return None
        w1 = relax.result.GetSolution(relax.w)
        if not math.isfinite(w1.sum()):
            return None
        # Stage 2: eq. 25 with each row relaxed by the violation stage 1 left
        # (at most eq. 29's, which then keeps stage 2 feasible), plus tol.
        t1 = np.maximum(a_hat - A_hat @ w1, 0.0)
        if eq29_within_limits:
            t1 = np.minimum(t1, t29)
        lb2 = a_hat - t1 - tol
        if G is None:
            ws.cost.UpdateCoefficients(-nu_nom)
            ws.constraint.UpdateCoefficients(A_hat, lb2, ws.ub)
            w2 = _solution(
                relax.stage2_solver, ws.prog, relax.stage2_result, relax.stage2_options
            )
        else:
            qp = ws.limited
            qp.cost.UpdateCoefficients(-nu_nom)
            qp.constraint.UpdateCoefficients(A_hat, lb2, ws.ub)
            self._update_torque_rows(qp.torque, G, tau_nom, nu_nom)
            w2 = _solution(
                relax.stage2_solver, qp.prog, relax.stage2_result, relax.stage2_options
            )
        nu = w1 if w2 is None else w2
        # Never worse than eq. 29 on a row (when eq. 29 meets the limits)
        # beyond the stage-2 loosening tol and as much again for the solvers'
        # accuracy, and within the limits.
        t = np.maximum(a_hat - A_hat @ nu, 0.0)
        if eq29_within_limits and np.any(t > t29 + 2.0 * tol):
            return None
        if G is not None and not self._within_limits(tau_nom + G @ (nu - nu_nom), 1e-6):
            return None
        return nu

    def _Output(
        self,
        ws,
        terms,
        tau_nom,
        nu,
        nu_nom,
        tau,
        slack,
        status,
        failures,
    ):
        """Eq. 28, ``tau_safe = tau_nom + B^-1 M (nu - nu_nom)`` (``tau`` when
        the solve already evaluated it within the limits), and the
        diagnostics, into the workspace (``ws.tau``, ``ws.diag``)."""
        diag = ws.diag  # h and hdot were written with the rows
        if nu is nu_nom:
            tau = tau_nom
            ws.tau[:] = tau_nom
            delta_norm = 0.0
        elif tau is not None:
            delta = tau - tau_nom
            ws.tau[:] = tau
            delta_norm = math.sqrt(delta @ delta)
        else:
            delta = self._mass(terms) @ (nu - nu_nom)  # eq. 28
            if not self._actuation_is_identity:
                delta = terms.actuation_inverse @ delta
            tau = tau_nom + delta
            if self._tau_lo is not None and not self._within_limits(tau):
                tau, slack = self._clip_to_limits(
                    ws, terms, tau, tau_nom, nu_nom, slack
                )
                delta = tau - tau_nom
            ws.tau[:] = tau
            delta_norm = math.sqrt(delta @ delta)
        np.less_equal(slack, ws.active_threshold, out=ws.active)
        ws.nominal_torque[:] = tau_nom
        diag[self._status_index] = status
        diag[self._failures_index] = failures
        diag[self._delta_index] = delta_norm
        diag[self._sigma_index] = _sigma_min(terms)
        if status != QP_SOLVED:
            diag[self._violation_index], diag[self._unreachable_index] = _violations(
                ws.A, ws.lb, slack
            )
        else:
            diag[self._violation_index] = diag[self._unreachable_index] = 0.0
        if self._tau_lo is not None:
            diag[self._limits_active_index] = self._count_at_limits(tau)
        diag[self._rows_solved_index] = ws.rows_solved
        diag[self._rounds_index] = ws.rounds

    def _clip_to_limits(self, ws, terms, tau, tau_nom, nu_nom, slack):
        """tau clipped to the torque limits (it moves only by the solver's
        tolerance, unless eq. 29 exceeded them), and the rows' slack of the
        acceleration it then commands."""
        clipped = np.clip(tau, self._tau_lo, self._tau_hi)
        # The acceleration the clipped torque commands (eq. 28 inverted).
        B_delta = clipped - tau_nom
        if not self._actuation_is_identity:
            B_delta = terms.actuation @ B_delta
        nu = nu_nom + _solve_spd(self._mass(terms), B_delta)
        return clipped, ws.A @ nu - ws.lb

    def _count_at_limits(self, tau):
        """How many actuators are at a torque limit (within the active
        tolerance times ``1 + |limit|``)."""
        return float(
            sum(
                t <= lo_j or t >= hi_j
                for t, (lo_j, hi_j) in zip(
                    tau.tolist(), self._at_limit_pairs, strict=True
                )
            )
        )
