"""The safety filter: a CBF quadratic program on the joint accelerations.

For every barrier ``h_i`` on a control point ``p_i(q)`` the filter enforces
``hddot_i + k1(t) hdot_i + k0(t) h_i >= 0`` (eq. 16 in the errata's general
form), which is linear in the commanded acceleration nu (eq. 22)::

    b_i' nu >= a_i,
    b_i' = dh_i/dp J_i                                              (eq. 24)
    a_i  = -v' J_i' H_i J_i v - dh_i/dp Jdot_i v
           - k1 dh_i/dp J_i v - k0 h_i                              (eq. 23, 58)

and solves (eqs. 25-28)::

    nu_safe  = argmin ||w - nu_nom||^2  s.t.  b_i' w >= a_i,
    nu_nom   = M^-1 (tau_nom - C v - G - F)                         (eq. 27)
    tau_safe = M nu_safe + C v + G + F = tau_nom + M (nu_safe - nu_nom). (eq. 28)

Each barrier gives its own ``b_i`` and ``(h_i, hdot_i, hddot_drift_i)``, with
``hddot_drift_i = v' J_i' H_i J_i v + dh_i/dp Jdot_i v`` (the protocol of
``barriers/base.py``); the filter only stacks the rows and adds the gains.
The PTSf and the ESf differ only in the gain schedule (``schedules.py``).
The program is built once; each tick only updates its coefficients and calls
one solver instance (DAQP unless another is given). When nu_nom already
satisfies every row it is the QP's solution, and the tick skips the solver
(tau_safe = tau_nom). Where the time of a tick goes: docs/performance.md.

When the QP fails (solver error, infeasible, non-finite solution), the filter
tries the paper's feasible point (eq. 29) generalised to the schedule and to
several control points: ``nu = -k1 v - J+ Jdot v`` with J the stacked
Jacobians of the control points (``nu = -k1 v`` with joint-limit rows only).
On point rows alone whose stacked J has full row rank (Assumption 1; at most
n/3 points), ``b_i' nu - a_i = v' J_i' H_i J_i v + k0 h_i >= 0``: it meets
every row. On joint-limit rows alone, ``b' nu - a = k0 h >= 0``. Joint-limit
rows mixed with point rows (the joint row gets ``-sigma (J+ Jdot v)_j``), more
points than n/3 (``J J+ != I``), a J that lost rank, or torque limits it
exceeds: no such guarantee. The filter checks eq. 29 on every row and limit
and uses it when it holds (status 1). Otherwise it solves the least-violation
relaxation below (status 3), and keeps eq. 29 only if that fails too
(status 2). Every failure is counted in the diagnostics; the filter never
falls back to the nominal torque.

Obstacles live in the filter's context: each row's obstacle geometry is a
Drake numeric parameter (set with :meth:`SafetyFilter.SetObstacleParameters`),
and a moving obstacle's centre, velocity and acceleration come from an input
port ``"<name>_motion"`` (``barriers/moving.py``). One built filter then
serves many runs, each with its own context.

Robustness (docs/robustness.md). Three options, each off by default (then
the filter is the paper's, bit for bit):

- ``disturbance_torque`` input: an estimate dhat of the torque d the model
  lacks (``M vdot + C v + G + F = B tau + d``, e.g. a ``DisturbanceObserver``).
  Eq. 27 becomes ``nu_nom = M^-1 (B tau_nom - C v - G - F + dhat)``; eq. 28
  is unchanged (dhat cancels), so the arm's acceleration is
  ``nu + M^-1 (d - dhat)``: every row holds up to the estimation error.
- ``margin_rad_s2`` (eps): row i becomes ``b_i' nu >= a_i + eps ||b_i||``.
  It holds for the real arm whenever the joint-acceleration error
  ``||M^-1 (d - dhat)||`` is at most eps (``b_i' delta >= -||b_i|| eps``);
  the guarded set shrinks by ``h_i >= eps ||b_i|| / k0(t)``, which shrinks as
  the PTSf's k0 grows towards T.
- ``torque_limits=(lower, upper)``: ``lower <= tau_nom + B^-1 M (w - nu_nom)
  <= upper`` (eq. 28), rows of the same QP, linear in w. They are hard: the
  commanded torque is within them in every tick (clipped, if eq. 29 had to be
  used and exceeds them).

Least-violation relaxation (status 3), when the QP fails and eq. 29 does not
meet every row and limit. Each row's violation is measured as the distance,
in joint-acceleration space, from nu to its half-space, ``t_i = max(0, a_i -
b_i' nu) / ||b_i||`` (rad/s^2; the same whatever the scale of h). Stage 1
minimises ``sum_i t_i^2`` subject to the torque limits and, when eq. 29
meets the limits, ``t_i <= t_i(eq. 29)``: never worse than eq. 29 on any row.
Stage 2 takes, among the nu with exactly those violations, the one closest to
nu_nom (eq. 25 with the rows relaxed by ``||b_i|| t_i``). Both are solved
with DAQP (stage 1 with proximal iterations: its cost is only semidefinite).
The result is checked against eq. 29 row by row; if it is worse on a row (a
solver inaccuracy) or a solve fails, eq. 29 is used (status 2). A violated
row with ``b_i = 0`` (no acceleration changes it: J lost rank along its
gradient) is not relaxed: eq. 29, which brakes the joints, is kept (status 2).
"""

import copy
import math
import time
from array import array
from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import (
    DaqpSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    SolverInterface,
    SolverOptions,
)
from pydrake.systems.framework import (
    BasicVector,
    Context,
    DiscreteValues,
    EventStatus,
    InputPort,
    LeafSystem,
    ValueProducer,
)
from scipy.linalg import lapack

from ptsf_drake.barriers import JointLimitBarrier, PointBarrier
from ptsf_drake.barriers.blocks import RowSet, block_type_of, input_ports_of
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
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
        self.diag = np.zeros(SafetyFilter._make_slices(n, n_rows)["_size"])
        sl = SafetyFilter._make_slices(n, n_rows)
        self.h = self.diag[sl["h"]]
        self.hdot = self.diag[sl["hdot"]]
        self.active = self.diag[sl["active"]]
        self.nominal_torque = self.diag[sl["nominal_torque"]]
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
    cost is only semidefinite (w is free in it): DAQP with proximal
    iterations. Stage 2 reuses the filter's own program (eq. 25).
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
        self.solver = DaqpSolver()
        self.options = SolverOptions()
        self.options.SetOption(DaqpSolver.id(), "eps_prox", 1e-5)
        self.result = MathematicalProgramResult()
        self.stage2_solver = DaqpSolver()
        self.stage2_result = MathematicalProgramResult()


class SafetyFilter(LeafSystem):
    """The PTSf / ESf: minimally modifies a nominal torque to keep h_i >= 0.

    .. pydrake_system::

        name: SafetyFilter
        input_ports:
        - state
        - nominal_torque
        - nominal_acceleration (optional)
        - disturbance_torque (optional)
        - <obstacle>_motion (one per moving obstacle)
        output_ports:
        - safe_torque
        - diagnostics

    Both outputs are held in discrete state, updated every ``period_s``
    (a zero-order hold: no direct feedthrough, one QP per tick).

    ``nominal_acceleration`` (optional): the nu_nom that ``nominal_torque``
    was computed from, ``tau_nom = B^-1 (M nu_nom + C v + G + F)`` on this
    filter's model (``PrescribedTimeController``'s ``acceleration`` output).
    When connected, the filter uses it instead of solving eq. 27, and needs
    neither the bias terms nor, when nu_nom satisfies every row, M.

    ``disturbance_torque`` (optional): an estimate dhat of the generalized
    force the model lacks (one per velocity), used in eq. 27 when
    ``nominal_acceleration`` is not connected (the module docstring). Connect
    the same dhat the nominal controller compensates.

    ``<obstacle>_motion``: one port of 9 numbers ``(c, cdot, cddot)`` per
    moving obstacle (a :class:`~ptsf_drake.barriers.MovingBarrier` such as
    ``MovingSphereBarrier(radius_m=..., name="ball")``: port
    ``"ball_motion"``), shared by all the rows of that obstacle; connect e.g.
    ``TrajectorySource(trajectory, output_derivative_order=2)``.
    Non-finite values raise ``NonFiniteSignalError`` naming the port.

    **Obstacle parameters.** Every row whose shape has geometry parameters
    (:meth:`Barrier.parameters <ptsf_drake.barriers.Barrier.parameters>`:
    centres, radii, plane normals and offsets, box, capsule and cylinder
    geometry, moving spheres' radii) keeps them in the context as a numeric
    parameter, the obstacle as declared (before any growth by a link radius,
    which stays the row's). :meth:`SetObstacleParameters` and
    :meth:`GetObstacleParameters` set and read them by obstacle name; the
    rows of a context follow its parameters (bound once per change), so one
    diagram serves many runs. Values are validated when set and again when
    the rows are bound (a ``ConfigurationError`` naming the obstacle), and the
    initial-state check of the first tick applies to them.

    ``diagnostics`` holds, for m barriers: ``h`` (m), ``hdot`` (m), ``active``
    (m, 1 where the row is binding), ``qp_status`` (0 solved; 1 or 2: the
    fallback of eq. 29 was used, certified or not; 3: the least-violation
    relaxation was used), ``qp_failures`` (count so far, statuses 1-3),
    ``delta_tau_norm`` (``||tau_safe - tau_nom||``), ``sigma_min_J`` (the
    smallest singular value of the stacked control-point Jacobian,
    Assumption 1), ``nominal_torque`` (n, the tau_nom of the tick),
    ``max_violation`` (the largest ``max(0, a_i - b_i' nu) / ||b_i||`` of the
    commanded nu over the rows with ``b_i != 0``, rad/s^2; 0 when the QP was
    solved), ``unreachable_rows`` (violated rows with ``b_i = 0``) and
    ``torque_limits_active`` (actuators at a torque limit), ``rows_solved``
    (the rows the QP's last solve was given: a working set, ``qp.py``; 0
    when nu_nom met every row) and ``qp_rounds`` (the solves of the tick).
    Use
    :meth:`diagnostics_slices` to index it.

    Args:
        plant: the controller's model: a finalized, fully actuated plant
            (usually continuous). It may differ from the simulated plant.
        barriers: the barriers, each on a control point of ``plant``
            (``PointBarrier``) or on a joint (``JointLimitBarrier``); each
            gives its row through ``bind_row`` (``barriers/base.py``).
        schedule: ``PrescribedTimeSchedule`` (PTSf) or ``ExponentialSchedule``
            (ESf).
        period_s: the sampling period of the filter.
        solver: a solver instance for the QP (default: DAQP).
        active_tolerance: a row counts as active when its slack
            ``b' nu - a`` is below this times ``1 + |a|``.
        record_timing: record the wall time of every tick and of its phases
            (:meth:`tick_durations_s`, :meth:`tick_phases_s`; 48 bytes a
            tick). Off by default, so that a long run's memory stays bounded.
        margin_rad_s2: eps >= 0, a bound on the error of the joint
            acceleration (rad/s^2; m/s^2 for a prismatic joint) the rows must
            withstand: ``b_i' nu >= a_i + eps ||b_i||`` (module docstring).
        torque_limits: ``(lower, upper)``, one value per actuator each (N m;
            N for a prismatic joint; +-inf: unlimited), lower < upper; rows
            of the same QP (module docstring). None: no limits.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers: Sequence[PointBarrier | JointLimitBarrier],
        schedule: GainSchedule,
        period_s: float = 1e-3,
        solver: SolverInterface | None = None,
        active_tolerance: float = 1e-6,
        record_timing: bool = False,
        margin_rad_s2: float = 0.0,
        torque_limits: tuple[Sequence[float], Sequence[float]] | None = None,
    ):
        super().__init__()
        if not isinstance(schedule, GainSchedule):
            raise TypeError(
                f"schedule={schedule!r} must be a GainSchedule "
                "(PrescribedTimeSchedule or ExponentialSchedule)"
            )
        if not (isinstance(period_s, int | float) and math.isfinite(period_s)):
            raise ConfigurationError(f"period_s={period_s!r} must be a number")
        if period_s <= 0:
            raise ConfigurationError(f"period_s={period_s!r} must be > 0")
        horizon = getattr(schedule, "T", math.inf)
        if period_s >= horizon:
            raise ConfigurationError(
                f"period_s={period_s!r} must be shorter than T={horizon!r}"
            )
        self._barriers = list(barriers)
        for item in self._barriers:
            block_type_of(item)  # raises TypeError for an object with no rows
        self._schedule = schedule
        self.period_s = float(period_s)
        self._tol = float(active_tolerance)
        self._record_timing = bool(record_timing)
        solver = solver if solver is not None else DaqpSolver()
        if not solver.available() or not solver.enabled():
            raise ConfigurationError(
                f"the QP solver {solver.solver_id().name()} "
                "is not available in this Drake build"
            )
        # Each barrier's row, bound to the plant (as built: the rows of a
        # context are bound to its parameters, see _CalcObstacleRows); the
        # distinct control points they need, in order of first use.
        self._input_sizes = _input_sizes(self._barriers)
        self._built_rows = RowSet(plant, self._barriers, self._input_sizes)
        self._points: list[ControlPoint] = self._built_rows.points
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
        model = _Workspace(
            plant,
            self._points,
            len(self._barriers),
            solver,
            self._record_timing,
            self._tau_lo is not None,
        )
        n, m = model.terms.nv, len(self._barriers)
        self._n, self._m = n, m
        self._plant = plant
        self._actuation_is_identity = bool(
            np.array_equal(model.terms.actuation, np.eye(n))
        )

        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._tau_nom_port = self.DeclareVectorInputPort("nominal_torque", n)
        self._nu_nom_port = self.DeclareVectorInputPort("nominal_acceleration", n)
        # Robustness inputs (module docstring).
        self._dhat_port = self.DeclareVectorInputPort("disturbance_torque", n)
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(model)),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        # ---- obstacles in the context: parameters and motion inputs --------
        # Per row with a geometry vector, a numeric parameter (its value as
        # built is the default); per moving obstacle, an input port; the rows
        # bound to a context's parameters are a cache entry of that context.
        self._parameter_index: dict[int, int] = {}
        self._built_parameters: dict[int, np.ndarray] = {}
        for i, item in enumerate(self._barriers):
            vector = _parameters_of(item)
            if vector.size:
                self._built_parameters[i] = vector
                self._parameter_index[i] = self.DeclareNumericParameter(
                    BasicVector(vector)
                )
        self._motion_ports: list[tuple[str, InputPort]] = []
        for name, size in self._input_sizes.items():
            if self.HasInputPort(name):
                raise ConfigurationError(
                    f"a barrier's input port {name!r} clashes with the filter's "
                    "own port of that name; rename the obstacle"
                )
            self._motion_ports.append((name, self.DeclareVectorInputPort(name, size)))
        self._rows = self.DeclareCacheEntry(
            "obstacle_rows",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(self._built_rows)),
                calc=self._CalcObstacleRows,
            ),
            {self.all_parameters_ticket()},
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
        self._tau_index = self.DeclareDiscreteState(n)
        self._diag_index = self.DeclareDiscreteState(self._slices["_size"])
        self.DeclareInitializationDiscreteUpdateEvent(self._Initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._Update)
        self._safe_port = self.DeclareStateOutputPort("safe_torque", self._tau_index)
        self._diag_port = self.DeclareStateOutputPort("diagnostics", self._diag_index)

    # ---- public helpers -------------------------------------------------

    @property
    def barriers(self) -> list[PointBarrier | JointLimitBarrier]:
        return list(self._barriers)

    @property
    def schedule(self) -> GainSchedule:
        return self._schedule

    def get_state_input_port(self):
        return self._state_port

    def get_nominal_torque_input_port(self):
        return self._tau_nom_port

    def get_nominal_acceleration_input_port(self):
        return self._nu_nom_port

    def get_disturbance_torque_input_port(self):
        return self._dhat_port

    @property
    def margin_rad_s2(self) -> float:
        return self._margin

    @property
    def torque_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lower, upper)`` per actuator, or None."""
        if self._tau_lo is None:
            return None
        return self._tau_lo.copy(), self._tau_hi.copy()

    def get_safe_torque_output_port(self):
        return self._safe_port

    def get_diagnostics_output_port(self):
        return self._diag_port

    # ---- obstacles in the context ------------------------------------------

    def get_motion_input_port(self, name: str) -> InputPort:
        """The input port of moving obstacle ``name`` (``"<name>_motion"``; the
        port's own name is accepted too)."""
        for port_name, port in self._motion_ports:
            if name in (port_name, port_name.removesuffix("_motion")):
                return port
        names = [p.removesuffix("_motion") for p, _ in self._motion_ports]
        raise ConfigurationError(
            f"{name!r} is not a moving obstacle of this filter; its moving "
            f"obstacles: {', '.join(names) or 'none'}"
        )

    def obstacle_names(self) -> list[str]:
        """The obstacles whose geometry is a context parameter, in row order."""
        out = []
        for i in self._parameter_index:
            name = self._barriers[i].barrier.name
            if name not in out:
                out.append(name)
        return out

    def GetObstacleParameters(self, context: Context, name: str) -> dict:
        """``{field: value}`` of obstacle ``name`` in ``context`` (the filter's
        own context: ``GetMyContextFromRoot(root_context)``).

        ``name`` is an obstacle's name (its rows must agree) or a row's label.
        """
        self.ValidateContext(context)
        rows = self._rows_of_obstacle(name)
        values = [self._parameter_vector(context, i) for i in rows]
        if any(not np.array_equal(values[0], v) for v in values[1:]):
            labels = ", ".join(self._barriers[i].label for i in rows)
            raise ConfigurationError(
                f"the rows of obstacle {name!r} ({labels}) hold different "
                "geometry; name one row by its label"
            )
        return self._barriers[rows[0]].barrier.geometry(values[0])

    def SetObstacleParameters(self, context: Context, name: str, **geometry) -> None:
        """Sets fields of obstacle ``name``'s geometry in ``context``.

        Args:
            context: the filter's own context (from a diagram's:
                ``safety_filter.GetMyMutableContextFromRoot(root_context)``).
            name: an obstacle's name (every row of that obstacle is set) or a
                row's label (that row only).
            geometry: the fields to change, of the shape's
                :meth:`~ptsf_drake.barriers.Barrier.parameter_layout` (e.g.
                ``center_m=[0.7, -0.4, 0.2], radius_m=0.12`` for a sphere);
                the others keep their values in ``context``.

        Raises:
            ConfigurationError: no such obstacle, an unknown field, or a value
                out of range for the shape (naming the obstacle and the value);
                then nothing is changed.
        """
        self.ValidateContext(context)
        updates = []
        for i in self._rows_of_obstacle(name):
            shape = self._barriers[i].barrier
            current = shape.geometry(self._parameter_vector(context, i))
            unknown = [k for k in geometry if k not in current]
            if unknown:
                raise ConfigurationError(
                    f"obstacle {name!r} ({type(shape).__name__}) has no parameter "
                    f"{', '.join(unknown)}; its parameters: {', '.join(current)}"
                )
            vector = shape.parameter_vector({**current, **geometry})
            shape.with_parameters(vector)  # validates; raises naming the value
            updates.append((self._parameter_index[i], vector))
        for index, vector in updates:
            context.get_mutable_numeric_parameter(index).SetFromVector(vector)

    def _rows_of_obstacle(self, name: str) -> list[int]:
        rows = [
            i
            for i in self._parameter_index
            if name in (self._barriers[i].barrier.name, self._barriers[i].label)
        ]
        if not rows:
            raise ConfigurationError(
                f"{name!r} is not an obstacle with parameters of this filter; "
                f"its obstacles: {', '.join(self.obstacle_names()) or 'none'}"
            )
        return rows

    def _parameter_vector(self, context, row: int) -> np.ndarray:
        index = self._parameter_index[row]
        return np.array(context.get_numeric_parameter(index).get_value())

    def diagnostics_slices(self) -> dict[str, slice]:
        """Where each named quantity sits in the ``diagnostics`` vector."""
        return {k: v for k, v in self._slices.items() if not k.startswith("_")}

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

    def tick_durations_s(self, context) -> np.ndarray:
        """Wall-clock duration of every tick computed so far in ``context``.

        Needs ``record_timing=True``; raises ConfigurationError otherwise.
        Ticks of a filter without barriers are not timed.
        """
        return np.array(self._recorded(context).tick_seconds)

    def tick_phases_s(self, context) -> dict[str, np.ndarray]:
        """Per tick, the seconds spent in each part of the tick.

        Keys: ``robot_terms`` (M, bias, p, J, Jdot v), ``barrier_rows``,
        ``qp_update`` (nu_nom of eq. 27, the coefficient updates and the rows'
        slack), ``qp_solve`` (the solver call and reading its result; 0 when
        nu_nom meets every row) and ``output`` (eq. 28, the fallback of eq.
        29 and the diagnostics). Per tick they sum to :meth:`tick_durations_s`.
        Needs ``record_timing=True``; raises ConfigurationError otherwise.
        """
        phases = np.array(self._recorded(context).tick_phases).reshape(-1, 5)
        return {name: phases[:, i] for i, name in enumerate(_PHASES)}

    def _recorded(self, context):
        if not self._record_timing:
            raise ConfigurationError(
                "this SafetyFilter does not record its tick timings; construct "
                "it with record_timing=True"
            )
        return self._workspace.Eval(context)

    def CalcRows(
        self, t: float, q: np.ndarray, v: np.ndarray, context: Context | None = None
    ):
        """The QP rows at (t, q, v): returns (A, a, h, hdot) for all barriers.

        With ``context`` (the filter's), its obstacle parameters and motion
        inputs; without, the obstacles as built (a filter with moving
        obstacles needs a context). Uses a fresh model context; meant for
        tests and analysis, not the tick.
        ``a`` includes the margin ``eps ||b_i||`` of ``margin_rad_s2``.
        """
        if context is None:
            if self._motion_ports:
                raise ConfigurationError(
                    "CalcRows needs the filter's context for its moving "
                    "obstacles' motion inputs"
                )
            rows = self._built_rows
        else:
            self.ValidateContext(context)
            for name, port in self._motion_ports:
                if not port.HasValue(context):
                    raise ConfigurationError(
                        f"SafetyFilter: input port {name!r} is not connected; "
                        "connect the obstacle's (c, cdot, cddot), e.g. "
                        "TrajectorySource(trajectory, output_derivative_order=2)"
                    )
            rows = self._EvalRows(context)
        terms = RobotTerms(self._plant, self._points).Update(q, v, dynamics=False)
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

    # ---- the tick -------------------------------------------------------

    def _read_inputs(self, context):
        """The state ``x = (q, v)`` and tau_nom; raises if either is not finite."""
        x = self._state_port.Eval(context)
        tau_nom = self._tau_nom_port.Eval(context)
        # A finite sum is the fast proof (0.5 us) that every entry is finite.
        if not (math.isfinite(x.sum()) and math.isfinite(tau_nom.sum())):
            for name, value in (("state", x), ("nominal_torque", tau_nom)):
                if not np.all(np.isfinite(value)):
                    raise NonFiniteSignalError(
                        f"SafetyFilter: input port '{name}' holds non-finite "
                        f"values {np.asarray(value).tolist()} at "
                        f"t={context.get_time():g} s"
                    )
        return x, tau_nom

    def _read_nominal_acceleration(self, context):
        """The optional nu_nom input, or None when it is not connected."""
        return _read_optional(context, self._nu_nom_port)

    def _read_disturbance(self, context):
        """The optional dhat input, or None when it is not connected."""
        return _read_optional(context, self._dhat_port)

    def _Initialize(self, context, discrete_state: DiscreteValues):
        x, _ = self._read_inputs(context)
        q, v = x[: self._n], x[self._n :]
        t = context.get_time()
        if self._m:
            _, _, h, hdot = self.CalcRows(t, q, v, context)
            unsafe = [
                f"{self._barriers[i].label} (h={h[i]:.6g})"
                for i in range(self._m)
                if not h[i] > 0
            ]
            if unsafe:
                raise UnsafeInitialStateError(
                    "the initial state is not safe: h_i(0) must be > 0 for every "
                    "barrier; violated: " + ", ".join(unsafe)
                )
            rate = self._schedule.rate(t)
            y2 = hdot + rate * h  # eq. 12
            if np.any(y2 <= 0):
                need = float(np.max(-hdot / h))
                raise ConfigurationError(
                    f"the initial rate r(0)={rate:g} of {self._schedule!r} violates "
                    f"condition (13): it must exceed max_i(-hdot_i(0)/h_i(0)) = "
                    f"{need:g} so that y_i2(0) > 0"
                )
        return self._Update(context, discrete_state)

    def _Update(self, context, discrete_state: DiscreteValues):
        """One tick: robot terms, rows, nominal, solve or skip, fallback, output."""
        x, tau_nom = self._read_inputs(context)
        nu_nom = self._read_nominal_acceleration(context)
        ws = self._workspace.Eval(context)
        failures = context.get_discrete_state(self._diag_index).GetAtIndex(
            self._failures_index
        )
        if self._m == 0:
            self._HoldNominal(discrete_state, tau_nom, failures)
            return EventStatus.Succeeded()
        clock = time.perf_counter
        start = clock()
        terms = ws.terms.UpdateFromState(x, dynamics=nu_nom is None)
        t_terms = clock()
        q, v = x[: self._n], x[self._n :]
        # The rows b_i' nu >= a_i (eqs. 22-24).
        k1, k0 = self._schedule.gains(context.get_time())
        self._fill_rows(ws, self._EvalRows(context), terms, q, v, k1, k0)
        t_rows = clock()
        # The nominal acceleration (eq. 27) unless given, then the QP (eqs.
        # 25-26), or nu_nom itself when it meets every row (and limit).
        if nu_nom is None:
            dhat = self._read_disturbance(context)
            nu_nom = self._nominal_acceleration(terms, tau_nom, dhat)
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
        self._Output(
            discrete_state,
            ws,
            terms,
            tau_nom,
            nu,
            nu_nom,
            tau,
            slack,
            status,
            failures,
        )
        ws.RecordTick(start, t_terms, t_rows, t_qp, solve_s, mass_s)
        return EventStatus.Succeeded()

    def _EvalRows(self, context) -> RowSet:
        """The rows of ``context`` (bound to its parameters), with the motion
        inputs of its moving obstacles copied in; raises if one is not finite."""
        rows = self._rows.Eval(context)
        for name, port in self._motion_ports:
            value = port.Eval(context)
            if not math.isfinite(value.sum()):
                raise NonFiniteSignalError(
                    f"SafetyFilter: input port '{name}' holds non-finite values "
                    f"{value.tolist()} at t={context.get_time():g} s"
                )
            rows.inputs[name][:] = value
        return rows

    def _CalcObstacleRows(self, context, value: AbstractValue) -> None:
        """The cache entry ``obstacle_rows``: every barrier bound to the
        context's parameters (a row with its parameters as built keeps the
        built barrier)."""
        items = list(self._barriers)
        for i, index in self._parameter_index.items():
            vector = context.get_numeric_parameter(index).get_value()
            if not np.array_equal(vector, self._built_parameters[i]):
                items[i] = self._barriers[i].with_parameters(vector)
        current = value.get_value()
        if all(a is b for a, b in zip(current.items, items, strict=True)):
            return
        rows = RowSet(self._plant, items, self._input_sizes)
        if rows.points != self._points:
            raise ConfigurationError(
                "a barrier's with_parameters changed its control points"
            )
        value.set_value(rows)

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
                b = A[i]
                lb[i] = a + margin * math.sqrt(b @ b) if margin else a
                threshold[i] = tol * (1.0 + abs(a))  # of the "active" diagnostic
            return
        a = -drift - (k1 * hdot + k0 * h)  # eq. 23 (PTSf) or eq. 58 (ESf)
        if margin:  # a_i + eps ||b_i|| (module docstring)
            np.add(a, margin * np.sqrt(np.einsum("ij,ij->i", A, A)), out=lb)
        else:
            lb[:] = a
        np.multiply(tol, 1.0 + np.abs(a), out=threshold)

    def _nominal_acceleration(self, terms, tau_nom, dhat=None):
        """Eq. 27, ``nu_nom = M^-1 (B tau_nom - C v - G - F [+ dhat])``."""
        tau_gen = tau_nom if self._actuation_is_identity else terms.actuation @ tau_nom
        if dhat is None:
            return _solve_spd(terms.M, tau_gen - terms.bias)
        return _solve_spd(terms.M, tau_gen - terms.bias + dhat)

    def _torque_map(self, terms):
        """``B^-1 M``: the torque of an acceleration change (eq. 28)."""
        if self._actuation_is_identity:
            return terms.M
        return terms.actuation_inverse @ terms.M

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
        if terms.points:
            J = np.vstack([p.J for p in terms.points])
            Jdot_v = np.concatenate([p.Jdot_v for p in terms.points])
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
        tol = 1e-9 * (1.0 + np.abs(a))
        if np.any(~reachable & (slack29 < -tol)):
            return None  # no acceleration changes that row: keep eq. 29
        scale = np.where(reachable, norms, 1.0)
        # Eq. 29's violations: the caps of stage 1 when it meets the limits.
        t29 = np.maximum(-slack29, 0.0) / scale
        caps = t29 if eq29_within_limits else np.full(m, np.inf)
        relax = ws.relaxation
        if relax is None:
            relax = ws.relaxation = _Relaxation(n, m, self._tau_lo is not None)
        relax.A[:, :n] = np.where(reachable[:, None], A / scale[:, None], 0.0)
        lb1 = np.where(reachable, a / scale, -np.inf)
        relax.rows.UpdateCoefficients(relax.A, lb1, np.full(m, np.inf))
        relax.caps.UpdateLowerBound(np.zeros(m))
        relax.caps.UpdateUpperBound(np.where(reachable, caps, np.inf))
        G = self._torque_map(terms) if self._tau_lo is not None else None
        if G is not None:
            self._update_torque_rows(relax.torque, G, tau_nom, nu_nom)
        relax.solver.Solve(relax.prog, None, relax.options, relax.result)
        if relax.result.get_solution_result() != SolutionResult.kSolutionFound:
            return None
        w1 = relax.result.GetSolution(relax.w)
        if not math.isfinite(w1.sum()):
            return None
        # Stage 2: eq. 25 with each row relaxed by the violation stage 1 left.
        t1 = np.maximum(a - A @ w1, 0.0) / scale
        lb2 = np.where(reachable, a - scale * t1 - tol, -np.inf)
        if G is None:
            ws.cost.UpdateCoefficients(-nu_nom)
            ws.constraint.UpdateCoefficients(A, lb2, ws.ub)
            w2 = _solution(relax.stage2_solver, ws.prog, relax.stage2_result)
        else:
            qp = ws.limited
            qp.cost.UpdateCoefficients(-nu_nom)
            qp.constraint.UpdateCoefficients(A, lb2, ws.ub)
            self._update_torque_rows(qp.torque, G, tau_nom, nu_nom)
            w2 = _solution(relax.stage2_solver, qp.prog, relax.stage2_result)
        nu = w1 if w2 is None else w2
        # Never worse than eq. 29 on a row (when eq. 29 meets the limits), and
        # within the limits.
        t = np.maximum(a - A @ nu, 0.0) / scale
        if eq29_within_limits and np.any(t[reachable] > t29[reachable] + 1e-6):
            return None
        if G is not None and not self._within_limits(tau_nom + G @ (nu - nu_nom), 1e-6):
            return None
        return nu

    def _Output(
        self,
        discrete_state,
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
        diagnostics, into the discrete state."""
        tau_out = discrete_state.get_mutable_vector(self._tau_index)
        diag = ws.diag  # h and hdot were written with the rows
        if nu is nu_nom:
            tau = tau_nom
            tau_out.SetFromVector(tau_nom)
            delta_norm = 0.0
        elif tau is not None:
            delta = tau - tau_nom
            tau_out.SetFromVector(tau)
            delta_norm = math.sqrt(delta @ delta)
        else:
            delta = terms.M @ (nu - nu_nom)
            if not self._actuation_is_identity:
                delta = terms.actuation_inverse @ delta
            tau = tau_nom + delta
            if self._tau_lo is not None and not self._within_limits(tau):
                tau, slack = self._clip_to_limits(
                    ws, terms, tau, tau_nom, nu_nom, slack
                )
                delta = tau - tau_nom
            tau_out.SetFromVector(tau)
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
        discrete_state.get_mutable_vector(self._diag_index).SetFromVector(diag)

    def _clip_to_limits(self, ws, terms, tau, tau_nom, nu_nom, slack):
        """tau clipped to the torque limits (it moves only by the solver's
        tolerance, unless eq. 29 exceeded them), and the rows' slack of the
        acceleration it then commands."""
        clipped = np.clip(tau, self._tau_lo, self._tau_hi)
        # The acceleration the clipped torque commands (eq. 28 inverted).
        B_delta = clipped - tau_nom
        if not self._actuation_is_identity:
            B_delta = terms.actuation @ B_delta
        nu = nu_nom + _solve_spd(terms.M, B_delta)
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

    def _HoldNominal(self, discrete_state, tau_nom, failures):
        """A filter without barriers: tau_safe = tau_nom (clipped to the
        torque limits, if any)."""
        s = self._slices
        diag = discrete_state.get_mutable_vector(self._diag_index).get_mutable_value()
        diag[:] = 0.0
        diag[s["nominal_torque"]] = tau_nom
        tau = tau_nom
        if self._tau_lo is not None:
            tau = np.clip(tau_nom, self._tau_lo, self._tau_hi)
            diag[s["torque_limits_active"]] = self._count_at_limits(tau)
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(tau)
        diag[s["qp_failures"]] = failures


def _solution(solver, prog, result) -> np.ndarray | None:
    """Solves ``prog`` (whose only variables are w) into ``result``: its
    solution, or None if not found or not finite."""
    solver.Solve(prog, None, None, result)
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


def _parameters_of(item) -> np.ndarray:
    """A row's obstacle geometry vector (empty: none, or not a shape's row)."""
    parameters = getattr(item, "parameters", None)
    if not callable(parameters):
        return np.zeros(0)
    return np.asarray(parameters(), dtype=float).reshape(-1)


def _solve_spd(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^-1 b for the (symmetric positive definite) mass matrix M.

    LAPACK's Cholesky solve (1 us) instead of ``np.linalg.solve`` (4 us);
    falls back to the LU solve if M is not numerically positive definite.
    """
    _, x, info = lapack.dposv(M, b)
    return x if info == 0 else np.linalg.solve(M, b)


def _read_optional(context, port):
    """An optional input port's value, or None when it is not connected;
    raises if it is not finite."""
    if not port.HasValue(context):
        return None
    value = port.Eval(context)
    if not math.isfinite(value.sum()) and not np.all(np.isfinite(value)):
        raise NonFiniteSignalError(
            f"SafetyFilter: input port '{port.get_name()}' holds non-finite "
            f"values {value.tolist()} at t={context.get_time():g} s"
        )
    return value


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
    points = terms.points
    if not points:  # joint-limit rows only: no Jacobian
        return math.nan
    if 3 * len(points) > terms.nv:
        # More rows than joints: the stacked J cannot have full row rank.
        return 0.0
    J = points[0].J if len(points) == 1 else np.vstack([p.J for p in points])
    singular, info = lapack.dgesdd(J, compute_uv=0)[1::2]
    if info != 0:
        return float(np.linalg.svd(J, compute_uv=False)[-1])
    return float(singular[-1])
