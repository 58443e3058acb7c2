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

The PTSf and the ESf differ only in the gain schedule (``schedules.py``).
The program is built once; each tick only updates its coefficients and calls
one solver instance (DAQP unless another is given).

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
from collections.abc import Sequence
from dataclasses import dataclass, field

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
    BasicVector,
    DiscreteValues,
    EventStatus,
    LeafSystem,
    ValueProducer,
)

from ptsf_drake.barriers import Barrier
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.robot_terms import ControlPoint, PointKinematics, RobotTerms
from ptsf_drake.schedules import GainSchedule

# Status codes reported in the diagnostics' ``qp_status`` entry.
QP_SOLVED = 0
QP_FAILED_FEASIBLE_FALLBACK = 1  # eq. 29 used, and it satisfies every row
QP_FAILED_UNCERTIFIED_FALLBACK = 2  # eq. 29 used, but some row is not met (J
# lost rank, or the rows are non-finite): no guarantee for this tick


@dataclass(frozen=True)
class PointBarrier:
    """A barrier h(p) applied to one control point of the plant."""

    barrier: Barrier
    point: ControlPoint = field(default_factory=ControlPoint)
    name: str = ""
    """A label for logs and plots (default: the barrier's name)."""

    @property
    def label(self) -> str:
        return self.name or self.barrier.name


def barrier_row(
    barrier: Barrier, kin: PointKinematics, v: np.ndarray, k1: float, k0: float
) -> tuple[float, np.ndarray, float, float]:
    """One QP row ``b' nu >= a`` of eqs. 22-24 (or 58); returns (a, b, h, hdot)."""
    p = kin.p
    grad = barrier.gradient(p)
    Jv = kin.J @ v
    h = barrier.value(p)
    hdot = float(grad @ Jv)  # eq. 45
    b = grad @ kin.J  # eq. 24
    a = -float(Jv @ barrier.hessian(p) @ Jv) - float(grad @ kin.Jdot_v)
    a -= k1 * hdot + k0 * h  # eq. 23 (PTSf) or eq. 58 (ESf)
    return a, b, h, hdot


class _Workspace:
    """Per-context scratch: the controller-side model and the QP built once."""

    def __init__(self, plant, points, n_rows, solver):
        self.terms = RobotTerms(plant, points)
        n = self.terms.nv
        self.A = np.zeros((n_rows, n), order="F")
        self.lb = np.zeros(n_rows)
        self.ub = np.full(n_rows, np.inf)
        self.prog = MathematicalProgram()
        self.w = self.prog.NewContinuousVariables(n, "nu")
        self.eye = np.eye(n)
        self.cost = self.prog.AddQuadraticCost(
            self.eye, np.zeros(n), self.w, is_convex=True
        ).evaluator()  # eq. 25: 1/2 w'w - nu_nom' w
        self.constraint = (
            self.prog.AddLinearConstraint(self.A, self.lb, self.ub, self.w).evaluator()
            if n_rows
            else None
        )  # eq. 26
        self.solver = solver
        self.result = MathematicalProgramResult()
        self.tick_seconds: list[float] = []  # wall time of each tick
        self._args = (plant, points, n_rows, solver)

    def __deepcopy__(self, memo):
        return _Workspace(*self._args)


class SafetyFilter(LeafSystem):
    """The PTSf / ESf: minimally modifies a nominal torque to keep h_i >= 0.

    .. pydrake_system::

        name: SafetyFilter
        input_ports:
        - state
        - nominal_torque
        output_ports:
        - safe_torque
        - diagnostics

    Both outputs are held in discrete state, updated every ``period_s``
    (a zero-order hold: no direct feedthrough, one QP per tick).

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
        barriers: the barriers, each on a control point of ``plant``.
        schedule: ``PrescribedTimeSchedule`` (PTSf) or ``ExponentialSchedule``
            (ESf).
        period_s: the sampling period of the filter.
        solver: a solver instance for the QP (default: DAQP).
        active_tolerance: a row counts as active when its slack
            ``b' nu - a`` is below this times ``1 + |a|``.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers: Sequence[PointBarrier],
        schedule: GainSchedule,
        period_s: float = 1e-3,
        solver: SolverInterface | None = None,
        active_tolerance: float = 1e-6,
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
            if not isinstance(item, PointBarrier):
                raise TypeError(f"{item!r} is not a PointBarrier")
        self._schedule = schedule
        self.period_s = float(period_s)
        self._tol = float(active_tolerance)
        solver = solver if solver is not None else DaqpSolver()
        if not solver.available() or not solver.enabled():
            raise ConfigurationError(f"the QP solver {solver.solver_id().name()} "
                                     "is not available in this Drake build")
        # Distinct control points; each barrier refers to one by index.
        self._points: list[ControlPoint] = []
        self._point_of_barrier = []
        for item in self._barriers:
            if item.point not in self._points:
                self._points.append(item.point)
            self._point_of_barrier.append(self._points.index(item.point))
        model = _Workspace(plant, self._points, len(self._barriers), solver)
        n, m = model.terms.nv, len(self._barriers)
        self._n, self._m = n, m
        self._plant = plant

        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._tau_nom_port = self.DeclareVectorInputPort("nominal_torque", n)
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(model)),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        self._slices = self._make_slices(n, m)
        self._tau_index = self.DeclareDiscreteState(n)
        self._diag_index = self.DeclareDiscreteState(self._slices["_size"])
        self.DeclareInitializationDiscreteUpdateEvent(self._Initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._Update)
        self._safe_port = self.DeclareStateOutputPort("safe_torque", self._tau_index)
        self._diag_port = self.DeclareStateOutputPort("diagnostics", self._diag_index)

    # ---- public helpers -------------------------------------------------

    @property
    def barriers(self) -> list[PointBarrier]:
        return list(self._barriers)

    @property
    def schedule(self) -> GainSchedule:
        return self._schedule

    def get_state_input_port(self):
        return self._state_port

    def get_nominal_torque_input_port(self):
        return self._tau_nom_port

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
        """Wall-clock duration of every tick computed so far in ``context``."""
        return np.array(self._workspace.Eval(context).tick_seconds)

    def CalcRows(self, t: float, q: np.ndarray, v: np.ndarray):
        """The QP rows at (t, q, v): returns (A, a, h, hdot) for all barriers.

        Uses a fresh model context; meant for tests and analysis, not the tick.
        """
        terms = RobotTerms(self._plant, self._points).Update(q, v, dynamics=False)
        return self._rows(terms, v, *self._schedule.gains(t))

    # ---- the tick -------------------------------------------------------

    def _rows(self, terms, v, k1, k0):
        m, n = self._m, self._n
        A, a = np.zeros((m, n)), np.zeros(m)
        h, hdot = np.zeros(m), np.zeros(m)
        for i, item in enumerate(self._barriers):
            kin = terms.points[self._point_of_barrier[i]]
            a[i], A[i], h[i], hdot[i] = barrier_row(item.barrier, kin, v, k1, k0)
        return A, a, h, hdot

    def _read_inputs(self, context):
        x = self._state_port.Eval(context)
        tau_nom = self._tau_nom_port.Eval(context)
        for name, value in (("state", x), ("nominal_torque", tau_nom)):
            if not np.all(np.isfinite(value)):
                raise NonFiniteSignalError(
                    f"SafetyFilter: input port '{name}' holds non-finite values "
                    f"{np.asarray(value).tolist()} at t={context.get_time():g} s"
                )
        return x[: self._n], x[self._n :], tau_nom

    def _Initialize(self, context, discrete_state: DiscreteValues):
        q, v, _ = self._read_inputs(context)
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
        q, v, tau_nom = self._read_inputs(context)
        ws = self._workspace.Eval(context)
        start = time.perf_counter()
        terms = ws.terms.Update(q, v)
        diag = discrete_state.get_mutable_vector(self._diag_index).get_mutable_value()
        failures = context.get_discrete_state(self._diag_index).value()[
            self._slices["qp_failures"]
        ][0]
        s = self._slices
        diag[:] = 0.0
        diag[s["nominal_torque"]] = tau_nom
        if self._m == 0:
            discrete_state.get_mutable_vector(self._tau_index).SetFromVector(tau_nom)
            diag[s["qp_failures"]] = failures
            return EventStatus.Succeeded()

        k1, k0 = self._schedule.gains(context.get_time())
        A, a, h, hdot = self._rows(terms, v, k1, k0)
        tau_gen = terms.actuation @ tau_nom
        nu_nom = np.linalg.solve(terms.M, tau_gen - terms.bias)  # eq. 27
        # Non-finite rows (a broken barrier) are not given to the solver: DAQP
        # reports "solved" for a NaN bound, and a NaN A throws. Use eq. 29.
        finite = bool(np.isfinite(A).all() and np.isfinite(a).all())
        if finite:
            ws.A[:] = A
            ws.lb[:] = a
            ws.cost.UpdateCoefficients(ws.eye, -nu_nom)
            ws.constraint.UpdateCoefficients(ws.A, ws.lb, ws.ub)
            ws.solver.Solve(ws.prog, None, None, ws.result)
        nu = None
        status = QP_SOLVED
        if finite and ws.result.get_solution_result() == SolutionResult.kSolutionFound:
            nu = ws.result.GetSolution(ws.w)
            if not np.all(np.isfinite(nu)):
                nu = None
        if nu is None:
            nu, certified = self._feasible_point(terms, v, k1, A, a)
            status = (
                QP_FAILED_FEASIBLE_FALLBACK
                if certified
                else QP_FAILED_UNCERTIFIED_FALLBACK
            )
            failures += 1
        delta_gen = terms.M @ (nu - nu_nom)
        tau_safe = tau_nom + terms.actuation_inverse @ delta_gen  # eq. 28
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(tau_safe)
        slack = A @ nu - a
        diag[s["h"]] = h
        diag[s["hdot"]] = hdot
        diag[s["active"]] = slack <= self._tol * (1.0 + np.abs(a))
        diag[s["qp_status"]] = status
        diag[s["qp_failures"]] = failures
        diag[s["delta_tau_norm"]] = np.linalg.norm(tau_safe - tau_nom)
        diag[s["sigma_min_J"]] = _sigma_min(terms)
        ws.tick_seconds.append(time.perf_counter() - start)
        return EventStatus.Succeeded()

    def _feasible_point(self, terms, v, k1, A, a):
        """Eq. 29 with the stacked Jacobian; returns (nu, satisfies_rows)."""
        J = np.vstack([p.J for p in terms.points])
        Jdot_v = np.concatenate([p.Jdot_v for p in terms.points])
        nu = -k1 * v - np.linalg.pinv(J) @ Jdot_v
        ok = bool(np.all(A @ nu - a >= -1e-9 * (1.0 + np.abs(a))))
        return nu, ok


def _sigma_min(terms: RobotTerms) -> float:
    J = np.vstack([p.J for p in terms.points])
    return float(math.sqrt(max(np.linalg.eigvalsh(J @ J.T)[0], 0.0)))
