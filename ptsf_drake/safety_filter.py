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

A discrete plant (``implicit_damping_step_s``, default the filter's plant's
``time_step()``). Drake's discrete ``MultibodyPlant`` integrates the joint
damping D implicitly: over a step h, ``(M + h D) v+ = M v + h (B tau - C v -
G - D v)``, the damping evaluated at v+ (its ``D v+ = D v + h D (v+ - v)/h``).
The acceleration the plant realises, ``(v+ - v) / h``, is then ``(M + h D)^-1
(B tau - C v - G - F)``, and eqs. 27-28 use ``M + h D`` in place of M: ``nu_nom
= (M + h D)^-1 (B tau_nom - C v - G - F)``, ``tau_safe = tau_nom + B^-1 (M +
h D) (nu_safe - nu_nom)``. On Baxter's wrist w2, ``h D / m`` is 1.2 at h = 1
ms: with M alone the plant realises less than half the acceleration the rows
ask for. h = 0 (a continuous plant, the paper's) gives M.

Least-violation relaxation (status 3), when the QP fails and eq. 29 does not
meet every row and limit. Each row's violation is measured as the distance,
in joint-acceleration space, from nu to its half-space, ``t_i = max(0, a_i -
b_i' nu) / ||b_i||`` (rad/s^2; the same whatever the scale of h). Stage 1
minimises ``sum_i t_i^2`` subject to the torque limits and, when eq. 29
meets the limits, ``t_i <= t_i(eq. 29)``: never worse than eq. 29 on any row.
Stage 2 takes, among the nu with exactly those violations, the one closest to
nu_nom (eq. 25 with the rows relaxed by ``||b_i|| t_i``). Stage 1 runs on
Clarabel (interior point: its cost is only semidefinite in nu, and the rows
may have lost rank), stage 2 on DAQP. Both stages work on the normalised
rows, with one tolerance in the same units, ``tol_i = 1e-9 (1 + |a_i| /
||b_i||)`` rad/s^2: stage 2 loosens row i by it, and the result may exceed
eq. 29's violation by at most ``2 tol_i`` (the loosening, and as much again
for the solvers' accuracy); if it does (or a solve fails), eq. 29 is used
(status 2). Where the QP is in fact feasible, stage 1's violations are
Clarabel's round-off (at most 8e-8 rad/s^2 on 523 random Baxter states) and
stage 2 is eq. 25's solution on rows loosened by that. A violated
row with ``b_i = 0`` (no acceleration changes it: J lost rank along its
gradient) is not relaxed: eq. 29, which brakes the joints, is kept (status 2).
"""

import copy
import math
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import SolverInterface
from pydrake.systems.framework import (
    Context,
    DiscreteValues,
    EventStatus,
    LeafSystem,
    ValueProducer,
)

from ptsf_drake.barriers import JointLimitBarrier, PointBarrier
from ptsf_drake.barriers.base import format_h
from ptsf_drake.engine import (  # noqa: F401 (the status codes, re-exported)
    _PHASES,
    QP_FAILED_FEASIBLE_FALLBACK,
    QP_FAILED_UNCERTIFIED_FALLBACK,
    QP_RELAXED,
    QP_SOLVED,
    FilterEngine,
)
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.obstacle_inputs import ObstacleInputs
from ptsf_drake.schedules import GainSchedule


class SafetyFilter(ObstacleInputs, LeafSystem):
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
        implicit_damping_step_s: h >= 0, the time step of the discrete plant
            the torque drives, which integrates ``plant``'s joint damping D
            implicitly: eqs. 27-28 use ``M + h D`` (module docstring). None:
            ``plant.time_step()`` (0 for a continuous model: M, the paper's).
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
        implicit_damping_step_s: float | None = None,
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
        # The computation (rows, QP, fallback, relaxation): ptsf_drake/engine.py.
        self._engine = engine = FilterEngine(
            plant=plant,
            barriers=barriers,
            schedule=schedule,
            solver=solver,
            active_tolerance=active_tolerance,
            record_timing=record_timing,
            margin_rad_s2=margin_rad_s2,
            torque_limits=torque_limits,
            implicit_damping_step_s=implicit_damping_step_s,
        )
        self._barriers = engine.barriers
        self._schedule = schedule
        self.period_s = float(period_s)
        self._record_timing = engine.record_timing
        # The rows as built (a context's rows are bound to its parameters, see
        # _CalcObstacleRows) and the distinct control points they need.
        self._input_sizes = engine.input_sizes
        self._built_rows = engine.built_rows
        self._points = engine.points
        model = engine.model_workspace
        n, m = model.terms.nv, engine.num_rows
        self._n, self._m = n, m
        self._plant = plant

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
        self._DeclareObstacleInputs(
            self._barriers, self._built_rows, self._input_sizes, engine.BindRows
        )

        self._slices = engine._slices
        self._failures_index = self._slices["qp_failures"].start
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
        return self._engine.margin_rad_s2

    @property
    def torque_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lower, upper)`` per actuator, or None."""
        return self._engine.torque_limits

    @property
    def engine(self) -> FilterEngine:
        """The filter's computation (ptsf_drake/engine.py), callable with no
        diagram."""
        return self._engine

    def get_safe_torque_output_port(self):
        return self._safe_port

    def get_diagnostics_output_port(self):
        return self._diag_port

    # ---- obstacles in the context ------------------------------------------

    def diagnostics_slices(self) -> dict[str, slice]:
        """Where each named quantity sits in the ``diagnostics`` vector."""
        return {k: v for k, v in self._slices.items() if not k.startswith("_")}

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
            self._CheckMotionConnected(context)
            rows = self._EvalRows(context)
        return self._engine.CalcRows(t, q, v, rows)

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
                f"{self._barriers[i].label} (h={format_h(self._barriers[i], h[i])})"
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
        """One tick of the engine (:meth:`FilterEngine.Tick`) into the state."""
        x, tau_nom = self._read_inputs(context)
        nu_nom = self._read_nominal_acceleration(context)
        ws = self._workspace.Eval(context)
        failures = context.get_discrete_state(self._diag_index).GetAtIndex(
            self._failures_index
        )
        self._engine.Tick(
            ws,
            lambda: self._EvalRows(context),
            context.get_time(),
            x,
            tau_nom,
            nu_nom,
            lambda: self._read_disturbance(context),
            failures,
        )
        discrete_state.get_mutable_vector(self._tau_index).SetFromVector(ws.tau)
        discrete_state.get_mutable_vector(self._diag_index).SetFromVector(ws.diag)
        return EventStatus.Succeeded()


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
