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
uses the paper's feasible point (eq. 29) generalised to the schedule and to
several control points: ``nu = -k1 v - J+ Jdot v`` with J the stacked
Jacobians of the control points. It satisfies every row whenever the stacked J
has full row rank (Assumption 1): then ``b_i' nu - a_i = v' J_i' H_i J_i v +
k0 h_i >= 0``. Every failure is counted in the diagnostics; the filter never
falls back to the nominal torque.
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
)
from pydrake.systems.framework import (
    DiscreteValues,
    EventStatus,
    LeafSystem,
    ValueProducer,
)
from scipy.linalg import lapack

from ptsf_drake.barriers import JointLimitBarrier, PointBarrier, motion_matrix
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.schedules import GainSchedule

# Status codes reported in the diagnostics' ``qp_status`` entry.
QP_SOLVED = 0
QP_FAILED_FEASIBLE_FALLBACK = 1  # eq. 29 used, and it satisfies every row
QP_FAILED_UNCERTIFIED_FALLBACK = 2  # eq. 29 used, but some row is not met (J
# lost rank, or the rows are non-finite): no guarantee for this tick

_PHASES = ("robot_terms", "barrier_rows", "qp_update", "qp_solve", "output")


class _Workspace:
    """Per-context scratch: the controller-side model and the QP built once.

    The cost of eq. 25, ``1/2 w'w - nu_nom' w``, is a fixed quadratic cost
    plus a linear cost: a tick only updates the linear cost's vector (0.3 us
    against 1.6 us for the quadratic cost's ``UpdateCoefficients``).
    """

    def __init__(self, plant, points, n_rows, solver, record_timing):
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
        # Per control point: its position P[k] and motion matrix K[k] = [J,
        # Jdot v, J v] (3 x (n + 2)), the inputs of the rows (barriers/base.py).
        self.P = [np.zeros(3) for _ in points]
        self.K = [np.zeros((3, n + 2), order="F") for _ in points]
        self.prog = MathematicalProgram()
        self.w = self.prog.NewContinuousVariables(n, "nu")
        self.prog.AddQuadraticCost(np.eye(n), np.zeros(n), self.w, is_convex=True)
        self.cost = self.prog.AddLinearCost(np.zeros(n), 0.0, self.w).evaluator()
        self.constraint = (
            self.prog.AddLinearConstraint(self.A, self.lb, self.ub, self.w).evaluator()
            if n_rows
            else None
        )  # eq. 26
        self.solver = solver
        self.result = MathematicalProgramResult()
        # With record_timing only (48 bytes a tick): the wall time of each tick,
        # and per tick its 5 phases (_PHASES), which sum to it.
        self.tick_seconds = array("d") if record_timing else None
        self.tick_phases = array("d") if record_timing else None
        self._args = (plant, points, n_rows, solver, record_timing)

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


class SafetyFilter(LeafSystem):
    """The PTSf / ESf: minimally modifies a nominal torque to keep h_i >= 0.

    .. pydrake_system::

        name: SafetyFilter
        input_ports:
        - state
        - nominal_torque
        - nominal_acceleration (optional)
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

    ``diagnostics`` holds, for m barriers: ``h`` (m), ``hdot`` (m), ``active``
    (m, 1 where the row is binding), ``qp_status`` (0 solved, 1 or 2: the
    fallback of eq. 29 was used), ``qp_failures`` (count so far),
    ``delta_tau_norm`` (``||tau_safe - tau_nom||``), ``sigma_min_J`` (the
    smallest singular value of the stacked control-point Jacobian,
    Assumption 1) and ``nominal_torque`` (n, the tau_nom of the tick). Use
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
            if not callable(getattr(item, "bind_row", None)):
                raise TypeError(
                    f"{item!r} is not a PointBarrier or a JointLimitBarrier "
                    "(it has no bind_row method)"
                )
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
        # Each barrier's row, bound to the plant; the distinct control points
        # they need, in order of first use (barriers/base.py).
        self._points: list[ControlPoint] = []
        self._row_functions = [
            item.bind_row(plant, self._points) for item in self._barriers
        ]
        model = _Workspace(
            plant, self._points, len(self._barriers), solver, self._record_timing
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
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(model)),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        self._slices = self._make_slices(n, m)
        sl = self._slices
        self._failures_index = sl["qp_failures"].start
        self._status_index = sl["qp_status"].start
        self._delta_index = sl["delta_tau_norm"].start
        self._sigma_index = sl["sigma_min_J"].start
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

    def get_safe_torque_output_port(self):
        return self._safe_port

    def get_diagnostics_output_port(self):
        return self._diag_port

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

    def CalcRows(self, t: float, q: np.ndarray, v: np.ndarray):
        """The QP rows at (t, q, v): returns (A, a, h, hdot) for all barriers.

        Uses a fresh model context; meant for tests and analysis, not the tick.
        """
        terms = RobotTerms(self._plant, self._points).Update(q, v, dynamics=False)
        m, n = self._m, self._n
        out = SimpleNamespace(
            A=np.zeros((m, n)),
            lb=np.zeros(m),
            h=np.zeros(m),
            hdot=np.zeros(m),
            active_threshold=np.zeros(m),
            P=[None] * len(self._points),
            K=[np.zeros((3, n + 2), order="F") for _ in self._points],
        )
        self._fill_rows(out, terms, q, v, *self._schedule.gains(t))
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
        if not self._nu_nom_port.HasValue(context):
            return None
        nu_nom = self._nu_nom_port.Eval(context)
        if not math.isfinite(nu_nom.sum()) and not np.all(np.isfinite(nu_nom)):
            raise NonFiniteSignalError(
                "SafetyFilter: input port 'nominal_acceleration' holds non-finite "
                f"values {nu_nom.tolist()} at t={context.get_time():g} s"
            )
        return nu_nom

    def _Initialize(self, context, discrete_state: DiscreteValues):
        x, _ = self._read_inputs(context)
        q, v = x[: self._n], x[self._n :]
        t = context.get_time()
        if self._m:
            _, _, h, hdot = self.CalcRows(t, q, v)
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
        self._fill_rows(ws, terms, q, v, k1, k0)
        t_rows = clock()
        # The nominal acceleration (eq. 27) unless given, then the QP (eqs.
        # 25-26), or nu_nom itself when it meets every row.
        if nu_nom is None:
            nu_nom = self._nominal_acceleration(terms, tau_nom)
        nu, slack, solve_s, mass_s = self._solve_or_skip(ws, terms, nu_nom)
        t_qp = clock()
        # The feasible point (eq. 29) when the QP failed.
        status = QP_SOLVED
        if nu is None:
            nu, slack, status = self._fallback(ws, terms, v, k1)
            failures += 1
        # The safe torque (eq. 28) and the diagnostics.
        self._Output(
            discrete_state, ws, terms, tau_nom, nu, nu_nom, slack, status, failures
        )
        ws.RecordTick(start, t_terms, t_rows, t_qp, solve_s, mass_s)
        return EventStatus.Succeeded()

    def _fill_rows(self, out, terms, q, v, k1, k0):
        """Eqs. 22-24 (or 58): row i, ``A[i] nu >= lb[i]``, of every barrier.

        Into ``out`` (the workspace): per control point k its position
        ``P[k]`` and ``K[k] = [J, Jdot v, J v]``; then each barrier writes its
        ``b_i`` into ``A[i]`` and gives (h_i, hdot_i, hddot_drift_i)
        (barriers/base.py); the gains are the same for all.
        """
        P, K = out.P, out.K
        for k, kin in enumerate(terms.points):
            P[k] = kin.p
            motion_matrix(kin.J, kin.Jdot_v, v, out=K[k])
        A, lb, h_out, hdot_out = out.A, out.lb, out.h, out.hdot
        threshold = out.active_threshold
        tol = self._tol
        for i, fill_row in enumerate(self._row_functions):
            h, hdot, hddot_drift = fill_row(A[i], q, v, P, K)
            a = -hddot_drift - (k1 * hdot + k0 * h)  # eq. 23 (PTSf) or eq. 58 (ESf)
            lb[i] = a
            threshold[i] = tol * (1.0 + abs(a))  # of the "active" diagnostic
            h_out[i] = h
            hdot_out[i] = hdot

    def _nominal_acceleration(self, terms, tau_nom):
        """Eq. 27, ``nu_nom = M^-1 (B tau_nom - C v - G - F)``."""
        tau_gen = tau_nom if self._actuation_is_identity else terms.actuation @ tau_nom
        return _solve_spd(terms.M, tau_gen - terms.bias)

    @staticmethod
    def _solve_or_skip(ws, terms, nu_nom):
        """Eqs. 25-26: nu_safe, nu_nom itself when it meets every row, or None
        when the QP fails; returns (nu, slack A nu - a, solver seconds, seconds
        computing M)."""
        A, a = ws.A, ws.lb
        slack = A @ nu_nom - a
        # Rows and nu_nom finite (a finite sum proves it); non-finite rows are
        # not given to the solver (the eq. 29 fallback handles them).
        finite = math.isfinite(slack.sum()) or (
            bool(np.isfinite(A).all() and np.isfinite(a).all())
            and bool(np.isfinite(nu_nom).all())
        )
        if not finite:
            return None, slack, 0.0, 0.0
        if slack.min() >= 0.0:
            # nu_nom meets every row: it is the QP's solution (the cost's
            # unconstrained minimiser is feasible), tau_safe = tau_nom.
            return nu_nom, slack, 0.0, 0.0
        clock = time.perf_counter
        mass_s = 0.0
        if not terms.has_mass_matrix:  # eq. 28 needs M
            t_mass = clock()
            terms.UpdateMassMatrix()
            mass_s = clock() - t_mass
        ws.cost.UpdateCoefficients(-nu_nom)
        ws.constraint.UpdateCoefficients(A, a, ws.ub)
        t_solve = clock()
        ws.solver.Solve(ws.prog, None, None, ws.result)
        nu = None
        if ws.result.get_solution_result() == SolutionResult.kSolutionFound:
            nu = ws.result.get_x_val()  # the program's only variables are w
            if not math.isfinite(nu.sum()) and not np.all(np.isfinite(nu)):
                nu = None
        solve_s = clock() - t_solve
        return nu, (None if nu is None else A @ nu - a), solve_s, mass_s

    @staticmethod
    def _fallback(ws, terms, v, k1):
        """Eq. 29 with the stacked Jacobian: returns (nu, slack, status)."""
        if not terms.has_mass_matrix:  # eq. 28 needs M
            terms.UpdateMassMatrix()
        A, a = ws.A, ws.lb
        if terms.points:
            J = np.vstack([p.J for p in terms.points])
            Jdot_v = np.concatenate([p.Jdot_v for p in terms.points])
            nu = -k1 * v - np.linalg.pinv(J) @ Jdot_v
        else:  # joint-limit rows only: b' nu - a = k0 h >= 0 exactly
            nu = -k1 * v
        certified = bool(np.all(A @ nu - a >= -1e-9 * (1.0 + np.abs(a))))
        status = (
            QP_FAILED_FEASIBLE_FALLBACK if certified else QP_FAILED_UNCERTIFIED_FALLBACK
        )
        return nu, A @ nu - a, status

    def _Output(
        self, discrete_state, ws, terms, tau_nom, nu, nu_nom, slack, status, failures
    ):
        """Eq. 28, ``tau_safe = tau_nom + B^-1 M (nu - nu_nom)``, and the
        diagnostics, into the discrete state."""
        tau_out = discrete_state.get_mutable_vector(self._tau_index)
        if nu is nu_nom:
            tau_out.SetFromVector(tau_nom)
            delta_norm = 0.0
        else:
            delta = terms.M @ (nu - nu_nom)
            if not self._actuation_is_identity:
                delta = terms.actuation_inverse @ delta
            tau_out.SetFromVector(tau_nom + delta)
            delta_norm = math.sqrt(delta @ delta)
        diag = ws.diag  # h and hdot were written with the rows
        np.less_equal(slack, ws.active_threshold, out=ws.active)
        ws.nominal_torque[:] = tau_nom
        diag[self._status_index] = status
        diag[self._failures_index] = failures
        diag[self._delta_index] = delta_norm
        diag[self._sigma_index] = _sigma_min(terms)
        discrete_state.get_mutable_vector(self._diag_index).SetFromVector(diag)

    def _HoldNominal(self, discrete_state, tau_nom, failures):
        """A filter without barriers: tau_safe = tau_nom."""
        s = self._slices
        diag = discrete_state.get_mutable_vector(self._diag_index).get_mutable_value()
        diag[:] = 0.0
        diag[s["nominal_torque"]] = tau_nom
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(tau_nom)
        diag[s["qp_failures"]] = failures


def _solve_spd(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^-1 b for the (symmetric positive definite) mass matrix M.

    LAPACK's Cholesky solve (1 us) instead of ``np.linalg.solve`` (4 us);
    falls back to the LU solve if M is not numerically positive definite.
    """
    _, x, info = lapack.dposv(M, b)
    return x if info == 0 else np.linalg.solve(M, b)


def _sigma_min(terms: RobotTerms) -> float:
    """The smallest singular value of the stacked control-point Jacobian."""
    points = terms.points
    if not points:  # joint-limit rows only: no Jacobian
        return math.nan
    if len(points) == 1:
        J = points[0].J
        return math.sqrt(max(_min_eig_sym3(J @ J.T), 0.0))
    J = np.vstack([p.J for p in points])
    return float(math.sqrt(max(np.linalg.eigvalsh(J @ J.T)[0], 0.0)))


def _min_eig_sym3(S: np.ndarray) -> float:
    """Smallest eigenvalue of a symmetric 3x3 matrix, in closed form.

    The trigonometric solution of the characteristic cubic (Smith 1961): 3 us
    in Python floats against 5 us for ``np.linalg.eigvalsh``; the absolute
    error is a few eps times the largest eigenvalue.
    """
    (a, d, e), (_, b, f), (_, _, c) = S.tolist()
    p1 = d * d + e * e + f * f
    m = (a + b + c) / 3.0
    a, b, c = a - m, b - m, c - m
    p2 = a * a + b * b + c * c + 2.0 * p1
    if p2 <= 0.0:
        return m  # S = m I
    p = math.sqrt(p2 / 6.0)
    det = a * (b * c - f * f) - d * (d * c - f * e) + e * (d * f - b * e)
    r = max(-1.0, min(1.0, det / (2.0 * p * p * p)))
    return m + 2.0 * p * math.cos(math.acos(r) / 3.0 + 2.0 * math.pi / 3.0)
