"""The filter engine: one tick of the safety filter, at either level, with no diagram.

:class:`FilterEngine` owns what is the same for the torque and the velocity
filter: the rows in blocks (``barriers/blocks.py``) from the stacked
kinematics of the control points, the working-set QP (``qp.py``), the
fallback and the least-violation relaxation (``relaxation.py``), the
diagnostics and the timing (``diagnostics.py``). What differs is a small
level object (``levels.py``): the decision variable (nu or v), how a row
block becomes a constraint ``A x >= lb`` (relative degree 2, eqs. 22-24; or
1, eqs. 12/14 with the sampled-data margin), the box (torque limits mapped
to nu; or velocity limits and the acceleration bound), the fallback (eq. 29,
or the stop) and the output (eq. 28's torque, or v). A tick:

    rows -> level: A x >= lb -> x_nom -> QP on a working set (x_nom itself
    when it meets every row and the box) -> fallback / relaxation -> output

The LeafSystems (``safety_filter.py``, ``velocity_filter.py``) hold the
per-run scratch (:meth:`FilterEngine.CreateWorkspace`) in a cache entry and
the state (the command, the diagnostics, the last command) in the context; a
test or a user's own loop calls the engine directly::

    engine = FilterEngine(plant=plant, barriers=barriers, schedule=schedule)
    result = engine.Solve(t, q, v, tau_nom)   # result.tau_safe, .status, .h, ...
    engine = FilterEngine(plant=plant, barriers=barriers, schedule=schedule,
                          level=VelocityLevel, period_s=1e-3)
    result = engine.Solve(t, q, None, v_nom)  # result.v_safe, ...
"""

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import DaqpSolver, SolverInterface

from ptsf_drake.barriers.blocks import RowSet, block_type_of, input_ports_of
from ptsf_drake.engine.diagnostics import (
    QP_FAILED_FEASIBLE_FALLBACK,
    QP_FAILED_UNCERTIFIED_FALLBACK,
    QP_RELAXED,
    QP_SOLVED,
    TickTimer,
    make_slices,
)
from ptsf_drake.engine.levels import TorqueLevel
from ptsf_drake.engine.qp import WorkingSetQP
from ptsf_drake.engine.relaxation import Relaxation, least_violation
from ptsf_drake.errors import ConfigurationError, NonFiniteSignalError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.schedules import GainSchedule


class Workspace:
    """Per-run scratch of an engine (a filter context holds one): the
    model's context, the rows' arrays, the QP's programs and working set,
    the diagnostics vector of the tick and the timings. A copy (a cloned
    context) is a fresh one."""

    def __init__(self, engine: "FilterEngine"):
        n, m = engine.level.n, engine.num_rows
        self.terms = RobotTerms(engine.plant, engine.points)
        self.A = np.zeros((m, n), order="F")  # the rows A x >= lb
        self.lb = np.zeros(m)
        self.drift = np.zeros(m)
        self.active_threshold = np.zeros(m)  # of the "active" diagnostic
        self.diag = np.zeros(engine.diagnostics_size)
        sl = engine._slices
        self.h = self.diag[sl["h"]]
        self.hdot = self.diag[sl["hdot"]]
        self.active = self.diag[sl["active"]]
        self.output = np.zeros(n)  # the tick's safe torque, or velocity
        self.qp = WorkingSetQP(n, m, engine.solver)
        if m:  # built now (not at the first solve of a run): every row's
            self.qp.program(m, False)  # program, which the relaxation solves too
        self.relaxation = None  # built at the first relaxed tick
        self.rows_solved = self.rounds = 0  # of the tick's QP
        self.timer = TickTimer(engine.record_timing)
        engine.level.Allocate(self, sl)
        self._engine = engine

    def __deepcopy__(self, memo):
        return Workspace(self._engine)


@dataclass(slots=True)
class TickResult:
    """One tick of :meth:`FilterEngine.Tick`: views of the workspace's
    arrays, valid until its next tick (copy what you keep)."""

    output: np.ndarray
    """The safe torque (eq. 28) or velocity."""
    diagnostics: np.ndarray
    """The diagnostics vector (:meth:`FilterEngine.diagnostics_slices`)."""
    command: np.ndarray | None
    """The QP's variable as commanded (nu, or the velocity level's x)."""
    nominal: np.ndarray | None
    """Its nominal value (nu_nom of eq. 27, or v_nom)."""
    status: int


@dataclass
class EngineResult:
    """One tick of :meth:`FilterEngine.Solve` (copies)."""

    output: np.ndarray
    """The safe torque (eq. 28) or the safe velocity."""
    nu: np.ndarray | None
    """The commanded acceleration (torque level; None at the velocity level
    or without rows)."""
    nu_nom: np.ndarray | None
    """The nominal acceleration (eq. 27, or as given; torque level)."""
    status: int
    """``QP_SOLVED`` (0), ``QP_FAILED_FEASIBLE_FALLBACK`` (1),
    ``QP_FAILED_UNCERTIFIED_FALLBACK`` (2) or ``QP_RELAXED`` (3)."""
    diagnostics: dict[str, np.ndarray]
    """Every entry of the diagnostics vector, by name."""

    @property
    def tau_safe(self) -> np.ndarray:
        """The output (the guard's name for its command at either level)."""
        return self.output

    @property
    def v_safe(self) -> np.ndarray:
        return self.output

    @property
    def h(self) -> np.ndarray:
        return self.diagnostics["h"]

    @property
    def hdot(self) -> np.ndarray:
        return self.diagnostics["hdot"]

    @property
    def active(self) -> np.ndarray:
        return self.diagnostics["active"] > 0.5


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


def _check_rows(barriers, level) -> None:
    """Every item gives rows (TypeError otherwise), of the relative degree
    the level needs."""
    for item in barriers:
        block = block_type_of(item)  # TypeError for an object with no rows
        if block is not None and not block.second_order and level.second_order:
            label = getattr(item, "label", None) or repr(item)
            raise ConfigurationError(
                f"{label}: its rows ({block.__name__}) give h and dh/dq only "
                "(relative degree 1); the torque filter needs hddot (eq. 22, "
                "the Hessian of h). Use it in a VelocitySafetyFilter, or "
                "closed-form rows (scene_barriers without distance_queries)"
            )


def _fill_motions(rows: RowSet, motions: dict) -> None:
    """Each moving obstacle's ``(c, cdot, cddot)`` from ``motions`` (by its
    port name ``"<name>_motion"`` or its name) into ``rows``."""
    for name in rows.inputs:
        given = motions.get(name)
        if given is None:
            given = motions.get(name.removesuffix("_motion"))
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


class FilterEngine:
    """The PTSf / ESf tick as plain Python objects (module docstring).

    Args:
        plant: the controller's model (finalized).
        barriers: the rows.
        schedule: ``PrescribedTimeSchedule`` or ``ExponentialSchedule``.
        level: :class:`~ptsf_drake.engine.levels.TorqueLevel` (default) or
            :class:`~ptsf_drake.engine.levels.VelocityLevel`.
        solver: the QP solver (default DAQP).
        active_tolerance: a row is active when its slack is below this times
            ``1 + |lb_i|``.
        record_timing: record every tick's wall time and phases.
        options: the level's own keywords (``margin_rad_s2``,
            ``torque_limits``, ``implicit_damping_step_s``; or ``period_s``,
            ``curvature_bounds``, ``velocity_limits``, ``acceleration_limit``,
            ``weights``).
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers: Sequence,
        schedule: GainSchedule,
        level: type = TorqueLevel,
        solver: SolverInterface | None = None,
        active_tolerance: float = 1e-6,
        record_timing: bool = False,
        **options,
    ):
        if not isinstance(schedule, GainSchedule):
            raise TypeError(
                f"schedule={schedule!r} must be a GainSchedule "
                "(PrescribedTimeSchedule or ExponentialSchedule)"
            )
        self._barriers = list(barriers)
        _check_rows(self._barriers, level)
        self._schedule = schedule
        self._tol = float(active_tolerance)
        self._record_timing = bool(record_timing)
        solver = solver if solver is not None else DaqpSolver()
        if not solver.available() or not solver.enabled():
            raise ConfigurationError(
                f"the QP solver {solver.solver_id().name()} "
                "is not available in this Drake build"
            )
        self.solver = solver
        self.plant = plant
        # The rows as built (a filter's context binds its own: BindRows) and
        # the distinct control points they need, in order of first use.
        self.input_sizes = _input_sizes(self._barriers)
        self.built_rows = RowSet(plant, self._barriers, self.input_sizes)
        self.points: list[ControlPoint] = self.built_rows.points
        self._m = len(self._barriers)
        self.level = level(
            plant=plant,
            barriers=self._barriers,
            schedule=schedule,
            active_tolerance=self._tol,
            **options,
        )
        self._slices = make_slices(self.level.DIAGNOSTICS, self.level.n, self._m)
        self.level.Index(self._slices)
        # The scratch a filter's contexts copy (it checks the plant, too).
        self.model_workspace = Workspace(self)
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
    def record_timing(self) -> bool:
        return self._record_timing

    @property
    def margin_rad_s2(self) -> float:
        """The torque level's margin eps (rad/s^2)."""
        return self.level.margin_rad_s2

    @property
    def torque_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The torque level's ``(lower, upper)`` per actuator, or None."""
        return self.level.torque_limits

    def diagnostics_slices(self) -> dict[str, slice]:
        """Where each named quantity sits in the diagnostics vector."""
        return {k: v for k, v in self._slices.items() if not k.startswith("_")}

    @property
    def diagnostics_size(self) -> int:
        return self._slices["_size"]

    def CreateWorkspace(self) -> Workspace:
        """Scratch for one run (a filter context holds one)."""
        return Workspace(self)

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

    def CalcRows(self, t: float, q, v, rows: RowSet, previous=None):
        """The rows at (t, q, v) on a fresh workspace: the level's tuple
        (torque: ``(A, a, h, hdot)``; velocity: ``(A, lb, h, e)``)."""
        ws = Workspace(self)
        return self.level.RowsAt(ws, rows, float(t), np.asarray(q, float), v, previous)

    def Tick(
        self,
        ws: Workspace,
        rows: RowSet,
        t: float,
        x: np.ndarray,
        nominal: np.ndarray,
        given=None,
        extra=None,
        failures: float = 0.0,
        previous: np.ndarray | None = None,
        measured: np.ndarray | None = None,
    ) -> TickResult:
        """One tick into ``ws`` (a :meth:`CreateWorkspace`).

        Args:
            rows: a :class:`RowSet` (:meth:`BindRows`, its motion inputs
                filled).
            x: the state ``(q, v)`` (or q alone at the velocity level).
            nominal: tau_nom, or v_nom.
            given: the torque level's nu_nom when given (else eq. 27).
            extra: the torque level's dhat (or a function returning it).
            failures: the count of failed QPs before this tick.
            previous: the velocity level's last command (its acceleration
                bound).
            measured: the velocity level's measured q, when ``x`` is the
                set point q_d (``h_measured``); None: x is measured.
        """
        level = self.level
        if self._m == 0:
            level.Hold(ws, nominal, failures, previous)
            return TickResult(ws.output, ws.diag, None, None, QP_SOLVED)
        clock = time.perf_counter
        start = clock()
        if measured is not None:
            if level.second_order:
                raise ConfigurationError(
                    "measured= is the velocity level's (a servo's set point "
                    "in x); the torque level reads the measured state itself"
                )
            level.Measure(ws, rows, t, measured, x)
        terms = level.UpdateTerms(ws, x, given is None)
        t_terms = clock()
        level.FillRows(ws, rows, terms, t, x, previous)
        t_rows = clock()
        x_nom = level.Nominal(ws, terms, nominal, given, extra)
        x_cmd, out, slack, solve_s, mass_s = self._SolveOrSkip(
            ws, terms, x_nom, nominal
        )
        t_qp = clock()
        status = QP_SOLVED
        if x_cmd is None:
            x_cmd, slack, status = self._Fallback(ws, terms, x, nominal, x_nom)
            failures += 1
        command = level.Output(
            ws, terms, nominal, x_cmd, x_nom, out, slack, status, failures
        )
        status = level.Flag(ws, status)
        ws.timer.Record(start, t_terms, t_rows, t_qp, solve_s, mass_s)
        return TickResult(ws.output, ws.diag, command, x_nom, status)

    def _SolveOrSkip(self, ws, terms, x_nom, nominal):
        """The QP (eqs. 25-26): x_nom itself when it meets every row and the
        box, or None when it fails; returns (x, the level's output when the
        box check computed it (else None), slack ``A x - lb``, solver
        seconds, seconds the level spent preparing, e.g. on M)."""
        level = self.level
        A, a = ws.A_qp, ws.lb
        ws.rows_solved = ws.rounds = 0
        slack = A @ x_nom - a
        # Rows and x_nom finite (a finite sum proves it); non-finite rows are
        # not given to the solver (the fallback handles them).
        finite = math.isfinite(slack.sum()) or (
            bool(np.isfinite(A).all() and np.isfinite(a).all())
            and bool(np.isfinite(x_nom).all())
        )
        if not finite:
            return None, None, slack, 0.0, 0.0
        rows_met = slack.min() >= 0.0
        nominal_in_box = level.NominalInBox(ws, nominal)
        if rows_met and nominal_in_box:
            # x_nom meets every row: it is the QP's solution (the cost's
            # unconstrained minimiser is feasible).
            return x_nom, nominal, slack, 0.0, 0.0
        clock = time.perf_counter
        prepare_s = level.PrepareSolve(ws, terms)
        t_solve = clock()
        # x_nom outside the box: the box binds at once (one solve with its
        # rows, not the rows' solve first that would leave it as well).
        box_first = level.boxed and not nominal_in_box
        x, out, x_slack = x_nom, None, slack
        if not rows_met and not box_first:  # eqs. 25-26, on a working set
            solution = ws.qp.Solve(
                A, a, x_nom, slack, active_threshold=ws.active_threshold
            )
            x, x_slack = solution.nu, solution.slack
            ws.rows_solved, ws.rounds = solution.rows_solved, solution.rounds
        if x is not None and level.boxed:
            # The box's rows too, if that solution (or x_nom) leaves it (the
            # solution of fewer rows, inside the box, is the full one's).
            inside = False
            if not box_first:
                inside, out = level.InBox(ws, terms, x, nominal, x_nom)
            if not inside:
                box = level.Box(ws, terms, nominal, x_nom)
                solution = ws.qp.Solve(
                    A,
                    a,
                    x_nom,
                    slack,
                    box=(box.G, box.lo, box.hi),
                    active_threshold=ws.active_threshold,
                )
                ws.rows_solved = solution.rows_solved
                ws.rounds += solution.rounds
                x, x_slack, out = solution.nu, solution.slack, None
        solve_s = clock() - t_solve
        return x, out, x_slack, solve_s, prepare_s

    def _Fallback(self, ws, terms, x, nominal, x_nom):
        """The level's fallback where it meets every row (and the box), else
        the relaxation, else the fallback uncertified: (x, slack, status)."""
        level = self.level
        x_f, slack, certified, in_box = level.Fallback(ws, terms, x, nominal, x_nom)
        if certified:
            return x_f, slack, QP_FAILED_FEASIBLE_FALLBACK
        if math.isfinite(slack.sum()) and math.isfinite(x_nom.sum()):
            box = level.Box(ws, terms, nominal, x_nom) if level.boxed else None
            work = ws.relaxation
            if work is None or (work.box is None) != (box is None):
                work = ws.relaxation = Relaxation(ws.qp, box is not None)
            relaxed = least_violation(work, ws.A_qp, ws.lb, x_nom, box, slack, in_box)
            if relaxed is not None:
                return relaxed, ws.A_qp @ relaxed - ws.lb, QP_RELAXED
        return x_f, slack, QP_FAILED_UNCERTIFIED_FALLBACK

    def Solve(
        self,
        t: float,
        q: np.ndarray,
        v: np.ndarray | None,
        nominal: np.ndarray,
        *,
        nu_nom: np.ndarray | None = None,
        disturbance_torque: np.ndarray | None = None,
        motions: dict[str, np.ndarray] | None = None,
        failures: float = 0.0,
        previous: np.ndarray | None = None,
        measured_positions: np.ndarray | None = None,
    ) -> EngineResult:
        """One tick at (t, q, v, nominal) with no diagram: the obstacles as
        built, the motion ``(c, cdot, cddot)`` of each moving obstacle in
        ``motions`` (by its port name ``"<name>_motion"`` or its name).
        ``nominal`` is tau_nom (torque level) or v_nom (velocity level, which
        reads q only; ``previous``: the last command, for its acceleration
        bound; ``measured_positions``: the arm's measured q when q is its
        set point q_d, for ``h_measured``).

        Successive calls share one workspace: the QP's working set starts from
        the rows active at the previous call, as in a run.
        """
        ws = self._solve_workspace
        if ws is None:
            ws = self._solve_workspace = self.CreateWorkspace()
            self._solve_rows = self.BindRows()
        rows = self._solve_rows
        _fill_motions(rows, motions or {})
        x = self.level.State(q, v)
        result = self.Tick(
            ws,
            rows,
            float(t),
            x,
            np.asarray(nominal, dtype=float),
            nu_nom,
            disturbance_torque,
            failures,
            previous,
            None
            if measured_positions is None
            else np.asarray(measured_positions, dtype=float),
        )
        diag = result.diagnostics.copy()
        sl = self.diagnostics_slices()
        acceleration = self.level.second_order
        return EngineResult(
            output=result.output.copy(),
            nu=(
                np.array(result.command, dtype=float)
                if acceleration and result.command is not None
                else None
            ),
            nu_nom=(
                np.array(result.nominal, dtype=float)
                if acceleration and result.nominal is not None
                else None
            ),
            status=int(result.status),
            diagnostics={k: diag[s] for k, s in sl.items()},
        )
