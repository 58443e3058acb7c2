r"""The PTSf and the ESf at relative degree 1: a filter on a joint-velocity command.

For an arm commanded in joint velocity (its servo on the robot), each barrier
``h_i(q, t)`` has relative degree 1 and the filter enforces the first stage of
the paper's backstepping (eqs. 12, 14; ``docs/velocity.md``)::

    hdot_i + alpha(t) h_i >= 0,     hdot_i = b_i' v + e_i,
    b_i' = dh_i/dp J_i  (eq. 24),   e_i = dh_i/dt (a moving obstacle: -dh/dp cdot)

with ``alpha = c m(t)`` (PTSf, m the saturated mu2) or ``rho`` (ESf):
``GainSchedule.first_order_gain``. It solves, for a command held over one
period dt::

    v_safe = argmin (v - v_nom)' W (v - v_nom)
             s.t.  b_i' v >= -alpha h_i - e_i + mu_i     (one row per barrier)
                   lo <= v <= hi                          (velocity limits)
                   |v - v_prev| <= a_max dt               (optional)

**The sampled-data margin** mu_i. Along the held command, ``phi(s) = h(q + s
v)`` has ``phi''(s) = (J v)' H (J v) + dh/dp Jdot(q + s v) v``; with H positive
semidefinite (a convex obstacle) the first term is >= 0. Given a bound
``lambda_i >= max(0, -phi''(s)) / |v|^2`` over the step (``curvature_bound``;
:func:`chain_curvature_bound` bounds ``|v' d2p/dq2 v| / |v|^2`` of a control
point, then ``lambda = kappa max |dh/dp|``), and ``mu_i = (dt / 2) lambda_i
v_max^2`` with ``v_max`` the largest ``|v|`` of the tick's box, the row gives

    h(q + s v) >= (1 - alpha s) h + (s / 2)(dt - s) lambda |v|^2 >= 0,   s in [0, dt],

if ``alpha dt <= 1``: h stays >= 0 between samples, not only at them. The
filter refuses a schedule with ``first_order_gain_max * dt > 1``. Joint-limit
rows are linear in q (phi'' = 0): their margin is 0. For a moving obstacle
phi'' also holds ``-dh/dp cddot``, which the margin does not cover: the
guarantee between samples is for obstacles at constant velocity over a period.

**Fallback.** When the QP fails (infeasible rows, e.g. the acceleration bound
cannot brake in time, or a solver error), the filter commands ``v = 0``
when that keeps every row: h is then unchanged over the period for every
static obstacle and joint limit, exactly (``qp_status`` 1). The stop ignores
the acceleration bound (it may exceed it). For a moving obstacle v = 0 keeps
the row only when ``alpha h_i + e_i >= 0`` (the obstacle not approaching
faster than the row allows). Otherwise, the torque filter's least-violation
relaxation (``engine.py``), at relative degree 1 (``qp_status`` 3):

1. ``t* = argmin ||t||^2`` over (v, t) s.t. ``b_i' v / ||b_i|| + t_i >= lb_i
   / ||b_i||``, ``t >= 0``, v in the tick's box (velocity limits and
   acceleration bound), and, when the box holds v = 0, ``t_i <=`` the stop's
   violation ``max(lb_i, 0) / ||b_i||`` (Clarabel: the cost is only
   semidefinite);
2. v = the QP (closest to v_nom, weighted) with each row relaxed by ``t*_i``
   (and a tolerance of 1e-9 (1 + |lb_i / ||b_i|||)), in the box.

Its ``max_violation`` (``max_i t_i``, units of h/s per unit of ``||b_i||``:
m/s for a distance) is never worse than the stop's on any row when the box
holds v = 0. If a violated row has ``b_i = 0`` or a stage fails, the stop is
kept (``qp_status`` 2: no guarantee for the tick).

Rows come from the same barriers and blocks as the torque filter's
(``barriers/blocks.py``, at ``v = 0``: ``A = b``, h and e), solved by the same
working-set QP (``qp.py``).
"""

import copy
import itertools
import math
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JointIndex
from pydrake.solvers import (
    ClarabelSolver,
    DaqpSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    SolverInterface,
)
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    DiscreteValues,
    EventStatus,
    InputPort,
    LeafSystem,
    OutputPort,
    ValueProducer,
)

from ptsf_drake.barriers import JointLimitBarrier
from ptsf_drake.barriers.base import format_h
from ptsf_drake.barriers.blocks import RowSet, block_type_of, build_row_set
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.obstacle_inputs import ObstacleInputs
from ptsf_drake.qp import WorkingSetQP
from ptsf_drake.robot_terms import ControlPoint, RobotTerms, resolve_frame
from ptsf_drake.schedules import GainSchedule

QP_SOLVED = 0
STOP_CERTIFIED = 1  # the QP failed; v = 0 keeps every row (static obstacles)
STOP_UNCERTIFIED = 2  # the QP failed; v = 0, but a moving obstacle's row is not met
QP_RELAXED = 3  # the QP failed and v = 0 does not keep every row: the
# least-violation relaxation (module docstring); ``max_violation`` says by how much

_UNREACHABLE_ROW = 1e-9  # ||b_i|| below this: no velocity changes the row
_RELAX_TOL = 1e-9  # the relaxation's tolerance on t_i, times 1 + |lb_i / ||b_i|||

_DIAGNOSTICS = (
    ("h", "m"),
    ("hdot", "m"),
    ("active", "m"),
    ("margin", "m"),
    ("qp_status", 1),
    ("qp_failures", 1),
    ("delta_v_norm", 1),
    ("nominal_velocity", "n"),
    ("velocity_limits_active", 1),
    ("rows_solved", 1),
    ("qp_rounds", 1),
    ("max_violation", 1),
)


def _slices(n: int, m: int) -> dict[str, slice]:
    out, start = {}, 0
    for name, size in _DIAGNOSTICS:
        k = {"m": m, "n": n}.get(size, size)
        out[name] = slice(start, start + k)
        start += k
    out["_size"] = slice(start, start)
    return out


def chain_curvature_bound(plant: MultibodyPlant, point: ControlPoint) -> float:
    """kappa >= ``|v' (d2p/dq2) v| / |v|^2`` of a control point, for every q.

    For a chain of revolute joints, ``d2p/dq_j dq_i = w_j x (w_i x (p - o_i))``
    (j before i), of norm at most ``L_i``, the distance from joint i's origin
    to p along the chain (the sum of the fixed distances between the origins
    of the joints after it, and to p). So ``|v' d2p/dq2 v| <= |v|' D |v|``
    with ``D_ij = L_max(i,j)``, and kappa is D's largest eigenvalue. Joints
    that do not move the point do not count. Prismatic joints are refused.
    """
    frame = resolve_frame(plant, point.frame)
    context = plant.CreateDefaultContext()
    # The chain of joints from the world to the point's body, base first.
    body = frame.body()
    chain = []
    while body.index() != plant.world_body().index():
        joint = next(
            plant.get_joint(JointIndex(i))
            for i in range(plant.num_joints())
            if plant.get_joint(JointIndex(i)).child_body().index() == body.index()
        )
        if joint.num_velocities() == 1:
            if "prismatic" in joint.type_name():
                raise ConfigurationError(
                    f"chain_curvature_bound: joint {joint.name()!r} is prismatic; "
                    "only revolute chains are bounded"
                )
            chain.append(joint)
        elif joint.num_velocities() != 0:
            raise ConfigurationError(
                f"chain_curvature_bound: joint {joint.name()!r} has "
                f"{joint.num_velocities()} velocities"
            )
        body = joint.parent_body()
    chain.reverse()
    world = plant.world_frame()
    origins = [j.frame_on_child().CalcPoseInWorld(context).translation() for j in chain]
    origins.append(
        plant.CalcPointsPositions(
            context, frame, np.asarray(point.p_BQ, float).reshape(3, 1), world
        )[:, 0]
    )
    steps = [np.linalg.norm(b - a) for a, b in itertools.pairwise(origins)]
    L = np.cumsum(steps[::-1])[::-1]  # L_i: from joint i's origin to p
    k = len(chain)
    D = np.array([[L[max(i, j)] for j in range(k)] for i in range(k)])
    return float(np.linalg.eigvalsh(D)[-1]) if k else 0.0


def _check_limits(limits, plant: MultibodyPlant, n: int):
    if limits is None:
        lo = np.array(plant.GetVelocityLowerLimits(), dtype=float)
        hi = np.array(plant.GetVelocityUpperLimits(), dtype=float)
        what = "the plant's velocity limits"
    else:
        try:
            arr = [np.array(x, dtype=float).reshape(-1) for x in limits]
        except (TypeError, ValueError):
            arr = None
        if arr is None or len(arr) != 2 or any(a.shape != (n,) for a in arr):
            raise ConfigurationError(
                f"velocity_limits={limits!r} must be (lower, upper), each {n} numbers"
            )
        lo, hi = arr
        what = f"velocity_limits={limits!r}"
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > 0) or np.any(hi < 0):
        raise ConfigurationError(
            f"{what}: each lower limit must be <= 0 and each upper limit >= 0 "
            f"(v = 0 is the filter's fallback); lower={lo.tolist()}, "
            f"upper={hi.tolist()}"
        )
    return lo, hi


def _check_per_joint(value, name: str, n: int, allow_none=True):
    if value is None and allow_none:
        return None
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    except (TypeError, ValueError):
        arr = None
    if arr is None or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ConfigurationError(
            f"{name}={value!r} must be one finite number > 0, or {n} of them"
        )
    return arr


class VelocitySafetyFilter(ObstacleInputs, LeafSystem):
    """The PTSf / ESf on a joint-velocity command (the module docstring).

    .. pydrake_system::

        name: VelocitySafetyFilter
        input_ports:
        - state (or positions)
        - nominal_velocity
        - <obstacle>_motion (one per moving obstacle)
        output_ports:
        - safe_velocity
        - diagnostics

    Both outputs are held in discrete state, updated every ``period_s``: the
    command computed from q(t_k) is held over [t_k, t_k + dt).

    ``diagnostics`` (m rows, n joints; :meth:`diagnostics_slices`): ``h``,
    ``hdot`` (``b' v_safe + e``, the rows' rate under the command), ``active``
    (1 where a row binds), ``margin`` (mu_i), ``qp_status`` (0 solved, 1 or 2
    the stop fallback, certified or not, 3 relaxed), ``qp_failures`` (count
    so far),
    ``delta_v_norm`` (``|v_safe - v_nom|``), ``nominal_velocity`` (n),
    ``velocity_limits_active`` (joints at a bound of the box),
    ``rows_solved`` and ``qp_rounds`` (the working-set QP's, 0 when v_nom met
    every row), ``max_violation`` (``max_i max(0, lb_i - b_i' v) / ||b_i||``
    of the command when the QP failed; 0 when it solved).

    Obstacles: the same barriers as :class:`~ptsf_drake.safety_filter.SafetyFilter`
    (``PointBarrier``, ``JointLimitBarrier``, moving obstacles with their
    ``"<name>_motion"`` port of ``(c, cdot, cddot)``); their geometry is a
    numeric parameter of the context (:meth:`SetObstacleParameters`).

    Args:
        plant: the controller's model (finalized; the kinematics of the
            control points).
        barriers: the rows.
        schedule: ``PrescribedTimeSchedule`` or ``ExponentialSchedule``; its
            ``first_order_gain_max * period_s`` must be <= 1.
        period_s: the period the command is held for.
        curvature_bound: lambda >= 0 (units of h per rad^2): one for every row
            not a joint limit, or one per barrier; 0 gives the continuous-time
            row only (no guarantee between samples).
        velocity_limits: ``(lower, upper)`` per joint (rad/s; lower <= 0 <=
            upper; default: the plant's).
        acceleration_limit: optional a_max > 0 per joint (rad/s^2):
            ``|v - v_prev| <= a_max dt``, v_prev the last command.
        weights: optional W > 0 per joint (diagonal): the cost
            ``(v - v_nom)' W (v - v_nom)``.
        positions_input: read a ``positions`` port (n) instead of ``state``
            (2n; its velocities are not used).
        solver: the QP solver (default DAQP).
        active_tolerance: a row is active when its slack is below this times
            ``1 + |lb_i|``.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers: Sequence,
        schedule: GainSchedule,
        period_s: float = 1e-3,
        curvature_bound: float | Sequence[float] = 0.0,
        velocity_limits=None,
        acceleration_limit=None,
        weights=None,
        positions_input: bool = False,
        solver: SolverInterface | None = None,
        active_tolerance: float = 1e-6,
    ):
        super().__init__()
        if not isinstance(schedule, GainSchedule):
            raise TypeError(f"schedule={schedule!r} must be a GainSchedule")
        if not (
            isinstance(period_s, int | float)
            and math.isfinite(period_s)
            and period_s > 0
        ):
            raise ConfigurationError(f"period_s={period_s!r} must be a number > 0")
        self.period_s = dt = float(period_s)
        alpha_max = schedule.first_order_gain_max
        if alpha_max * dt > 1.0:
            hint = (
                f"; use mu2_max <= 1 / (c dt) = {1.0 / (schedule.c * dt):g}"
                if hasattr(schedule, "mu2_max")
                else ""
            )
            raise ConfigurationError(
                f"alpha_max * period_s = {alpha_max:g} * {dt:g} = {alpha_max * dt:g} "
                f"> 1 for {schedule!r}: a command held for a period must have "
                f"alpha dt <= 1{hint}"
            )
        self._schedule = schedule
        self._barriers = list(barriers)
        for item in self._barriers:
            block_type_of(item)
        self._plant = plant
        self._built_rows = build_row_set(plant, self._barriers)
        self._input_sizes = {k: v.size for k, v in self._built_rows.inputs.items()}
        self._points = self._built_rows.points
        terms = RobotTerms(plant, self._points)
        n, m = terms.nv, len(self._barriers)
        self._n, self._m = n, m
        lam = np.asarray(curvature_bound, dtype=float)
        if lam.ndim == 0:
            lam = np.full(m, float(lam))
        if lam.shape != (m,) or not np.all(np.isfinite(lam)) or np.any(lam < 0):
            raise ConfigurationError(
                f"curvature_bound={curvature_bound!r} must be one finite number "
                f">= 0, or one per barrier ({m})"
            )
        linear = np.array([isinstance(b, JointLimitBarrier) for b in self._barriers])
        self._lambda = np.where(linear, 0.0, lam) if m else lam
        self._lo, self._hi = _check_limits(velocity_limits, plant, n)
        if np.any(self._lambda > 0) and not (
            np.all(np.isfinite(self._lo)) and np.all(np.isfinite(self._hi))
        ):
            raise ConfigurationError(
                "curvature_bound > 0 needs finite velocity limits (the margin "
                f"uses v_max); lower={self._lo.tolist()}, upper={self._hi.tolist()}"
            )
        self._accel = _check_per_joint(acceleration_limit, "acceleration_limit", n)
        self._has_margin = bool(np.any(self._lambda > 0))
        self._v_max2 = (
            float(np.sum(np.maximum(self._lo**2, self._hi**2)))
            if self._accel is None and self._has_margin
            else None
        )
        self._box_pairs = list(zip(self._lo.tolist(), self._hi.tolist(), strict=True))
        w = _check_per_joint(weights, "weights", n)
        self._sqrt_w = None if w is None else np.sqrt(w)
        self._tol = float(active_tolerance)
        solver = solver if solver is not None else DaqpSolver()
        if not solver.available() or not solver.enabled():
            raise ConfigurationError(
                f"the QP solver {solver.solver_id().name()} is not available"
            )
        self._solver = solver
        model = _Workspace(plant, self._points, n, m, solver)

        self._positions_input = bool(positions_input)
        if self._positions_input:
            self._q_port = self.DeclareVectorInputPort("positions", n)
        else:
            self._q_port = self.DeclareVectorInputPort("state", 2 * n)
        self._v_nom_port = self.DeclareVectorInputPort("nominal_velocity", n)
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(model)),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        self._DeclareObstacleInputs(
            self._barriers,
            self._built_rows,
            self._input_sizes,
            lambda items: RowSet(self._plant, items, self._input_sizes),
        )
        self._slices = _slices(n, m)
        self._at = {k: sl.start for k, sl in self._slices.items()}
        self._v_index = self.DeclareDiscreteState(n)
        self._diag_index = self.DeclareDiscreteState(self._slices["_size"].start)
        self.DeclareInitializationDiscreteUpdateEvent(self._Initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(dt, 0.0, self._Update)
        self._safe_port = self.DeclareStateOutputPort("safe_velocity", self._v_index)
        self._diag_port = self.DeclareStateOutputPort("diagnostics", self._diag_index)

    # ---- ports and properties ----------------------------------------------

    def get_state_input_port(self) -> InputPort:
        """The ``state`` port (or ``positions``, with ``positions_input``)."""
        return self._q_port

    def get_nominal_velocity_input_port(self) -> InputPort:
        return self._v_nom_port

    def get_safe_velocity_output_port(self) -> OutputPort:
        return self._safe_port

    def get_diagnostics_output_port(self) -> OutputPort:
        return self._diag_port

    @property
    def barriers(self) -> list:
        return list(self._barriers)

    @property
    def schedule(self) -> GainSchedule:
        return self._schedule

    @property
    def velocity_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._lo.copy(), self._hi.copy()

    def diagnostics_slices(self) -> dict[str, slice]:
        return {k: v for k, v in self._slices.items() if not k.startswith("_")}

    def _box(self, v_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The tick's bounds on v: the limits, and the acceleration bound."""
        if self._accel is None:
            return self._lo, self._hi
        step = self._accel * self.period_s
        return np.maximum(self._lo, v_prev - step), np.minimum(self._hi, v_prev + step)

    def _fill(self, ws, rows, t, q, lo, hi) -> None:
        """``A v >= lb`` (module docstring) of every barrier, at q."""
        # At v = 0: no Jdot v (0), which the rows' drift (unused) would read.
        terms = ws.terms.Update(q, ws.zero, dynamics=False, bias_acceleration=False)
        rows.fill(terms, q, ws.zero, ws.A, ws.h, ws.e, ws.drift)
        alpha = ws.alpha = self._schedule.first_order_gain(t)
        lb = ws.lb
        np.multiply(ws.h, -alpha, out=lb)  # eqs. 12, 14 (the first stage)
        lb -= ws.e
        if self._has_margin:  # mu_i = (dt / 2) lambda_i v_max^2
            v_max2 = self._v_max2
            if v_max2 is None:  # the tick's box (acceleration bound)
                v_max2 = float(np.sum(np.maximum(lo * lo, hi * hi)))
            np.multiply(0.5 * self.period_s * v_max2, self._lambda, out=ws.margin)
            lb += ws.margin

    def CalcRows(self, t: float, q: np.ndarray, context: Context | None = None):
        """(A, lb, h, e) at (t, q): the rows ``A v >= lb``, h and e = dh/dt
        (with the margin of the velocity limits' box). With ``context``, its
        obstacle parameters and motion inputs. For tests and analysis."""
        if context is None:
            if self._motion_ports:
                raise ConfigurationError(
                    "CalcRows needs the filter's context for its moving obstacles"
                )
            rows = self._built_rows
        else:
            self.ValidateContext(context)
            self._CheckMotionConnected(context)
            rows = self._EvalRows(context)
        ws = _Workspace(self._plant, self._points, self._n, self._m, self._solver)
        self._fill(ws, rows, t, np.asarray(q, float), self._lo, self._hi)
        return ws.A.copy(), ws.lb.copy(), ws.h.copy(), ws.e.copy()

    # ---- the tick --------------------------------------------------------------

    def _read(self, context):
        x = self._q_port.Eval(context)
        v_nom = self._v_nom_port.Eval(context)
        if not (math.isfinite(x.sum()) and math.isfinite(v_nom.sum())):
            for port, value in ((self._q_port, x), (self._v_nom_port, v_nom)):
                if not np.all(np.isfinite(value)):
                    raise NonFiniteSignalError(
                        f"VelocitySafetyFilter: input port '{port.get_name()}' holds "
                        f"non-finite values {np.asarray(value).tolist()} at "
                        f"t={context.get_time():g} s"
                    )
        return x[: self._n], v_nom

    def _Initialize(self, context, discrete_state: DiscreteValues):
        self._CheckMotionConnected(context)  # once: connections do not change
        q, _ = self._read(context)
        if self._m:
            ws = self._workspace.Eval(context)
            self._fill(
                ws, self._EvalRows(context), context.get_time(), q, self._lo, self._hi
            )
            unsafe = [
                f"{self._barriers[i].label} (h={format_h(self._barriers[i], ws.h[i])})"
                for i in range(self._m)
                if not ws.h[i] > 0
            ]
            if unsafe:
                raise UnsafeInitialStateError(
                    "the initial state is not safe: h_i(0) must be > 0 for every "
                    "barrier; violated: " + ", ".join(unsafe)
                )
        return self._Update(context, discrete_state)

    def _Update(self, context, discrete_state: DiscreteValues):
        q, v_nom = self._read(context)
        ws = self._workspace.Eval(context)
        diag = ws.diag
        at = self._at
        failures = context.get_discrete_state(self._diag_index).GetAtIndex(
            at["qp_failures"]
        )
        if self._accel is None:
            lo, hi, pairs = self._lo, self._hi, self._box_pairs
        else:
            lo, hi = self._box(context.get_discrete_state(self._v_index).get_value())
            pairs = list(zip(lo.tolist(), hi.tolist(), strict=True))
        ws.nominal[:] = v_nom
        status = QP_SOLVED
        ws.rows_solved = ws.rounds = 0
        if self._m:
            self._fill(ws, self._EvalRows(context), context.get_time(), q, lo, hi)
            slack = ws.A @ v_nom - ws.lb
            if slack.min() >= 0.0 and _inside(v_nom, pairs):
                v = v_nom
            else:
                v, slack = self._solve(ws, v_nom, slack, lo, hi, pairs)
                if v is None:  # the fallbacks (module docstring)
                    failures += 1
                    exact = ws.alpha * ws.h + ws.e  # the v = 0 row, margin 0
                    ok = bool(np.all(exact >= -1e-12 * (1.0 + np.abs(ws.lb))))
                    v = None if ok else self._relax(ws, v_nom, lo, hi, pairs)
                    if v is None:
                        v = ws.zero
                        status = STOP_CERTIFIED if ok else STOP_UNCERTIFIED
                        slack = -ws.lb
                    else:
                        status = QP_RELAXED
                        slack = ws.A @ v - ws.lb
            np.less_equal(slack, self._tol * (1.0 + np.abs(ws.lb)), out=ws.active)
            np.add(slack, ws.lb, out=ws.hdot)
            ws.hdot += ws.e  # b' v + e
        else:
            v = np.clip(v_nom, lo, hi)
        diag[at["max_violation"]] = (
            _max_violation(ws.A, slack) if self._m and status != QP_SOLVED else 0.0
        )
        diag[at["qp_status"]] = status
        diag[at["qp_failures"]] = failures
        d = v - v_nom
        diag[at["delta_v_norm"]] = math.sqrt(d @ d)
        tol = self._tol
        diag[at["velocity_limits_active"]] = sum(
            x <= lo_j + tol * (1.0 + abs(lo_j)) or x >= hi_j - tol * (1.0 + abs(hi_j))
            for x, (lo_j, hi_j) in zip(v.tolist(), pairs, strict=True)
        )
        diag[at["rows_solved"]] = ws.rows_solved
        diag[at["qp_rounds"]] = ws.rounds
        discrete_state.get_mutable_vector(self._v_index).SetFromVector(v)
        discrete_state.get_mutable_vector(self._diag_index).SetFromVector(diag)
        return EventStatus.Succeeded()

    def _solve(self, ws, v_nom, slack_nom, lo, hi, pairs, lb=None):
        """The QP on the working set (``qp.py``), with u = W^(1/2) v when
        weighted, on the rows ``A v >= lb`` (default the tick's): (v, A v -
        lb), or (None, None) if it fails. ``slack_nom`` is ``A v_nom - lb``
        (the same in u)."""
        lb = ws.lb if lb is None else lb
        s = self._sqrt_w
        if s is None:
            A, u_nom, G = ws.A, v_nom, ws.eye
        else:
            A, u_nom, G = ws.A / s, s * v_nom, np.diag(1.0 / s)
        # The rows first; the box's rows too only if that solution leaves it
        # (the solution of fewer rows, inside the box, is the full one's).
        solution = ws.qp.Solve(A, lb, u_nom, slack_nom=slack_nom)
        ws.rows_solved, ws.rounds = solution.rows_solved, solution.rounds
        if solution.nu is None:
            return None, None
        v = solution.nu if s is None else solution.nu / s
        if _inside(v, pairs):
            return v, solution.slack
        solution = ws.qp.Solve(A, lb, u_nom, slack_nom=slack_nom, torque=(G, lo, hi))
        ws.rows_solved = solution.rows_solved
        ws.rounds += solution.rounds
        if solution.nu is None:
            return None, None
        return (solution.nu if s is None else solution.nu / s), solution.slack

    def _relax(self, ws, v_nom, lo, hi, pairs):
        """The least-violation relaxation (module docstring): its v, or None
        (a violated row with b = 0, a failed stage, or worse than the stop
        on a row)."""
        A, lb = ws.A, ws.lb
        m, n = A.shape
        norms = np.sqrt(np.einsum("ij,ij->i", A, A))
        reachable = norms > _UNREACHABLE_ROW
        if np.any(~reachable & (lb > 1e-9 * (1.0 + np.abs(lb)))):
            return None  # no velocity changes that row: keep the stop
        scale = np.where(reachable, norms, 1.0)
        A_hat = np.where(reachable[:, None], A / scale[:, None], 0.0)
        lb_hat = np.where(reachable, lb / scale, -np.inf)
        tol = _RELAX_TOL * (1.0 + np.abs(np.where(reachable, lb_hat, 0.0)))
        stop_in_box = bool(np.all(lo <= 0.0) and np.all(hi >= 0.0))
        t_stop = np.maximum(lb, 0.0) / scale  # the stop's violations
        relax = ws.relaxation
        if relax is None:
            relax = ws.relaxation = _Relaxation(n, m)
        relax.A[:, :n] = A_hat
        relax.rows.UpdateCoefficients(relax.A, lb_hat, np.full(m, np.inf))
        relax.caps.UpdateUpperBound(np.where(reachable & stop_in_box, t_stop, np.inf))
        relax.box.UpdateLowerBound(lo)
        relax.box.UpdateUpperBound(hi)
        relax.solver.Solve(relax.prog, None, None, relax.result)
        if relax.result.get_solution_result() != SolutionResult.kSolutionFound:
            return None
        v1 = np.clip(relax.result.GetSolution(relax.v), lo, hi)
        if not math.isfinite(v1.sum()):
            return None
        # Stage 2: the QP with each row relaxed by what stage 1 left.
        t1 = np.maximum(lb_hat - A_hat @ v1, 0.0)
        if stop_in_box:
            t1 = np.minimum(t1, t_stop)
        lb2 = np.where(reachable, (lb_hat - t1 - tol) * scale, -np.inf)
        v2, _ = self._solve(ws, v_nom, A @ v_nom - lb2, lo, hi, pairs, lb2)
        v = v1 if v2 is None else np.clip(v2, lo, hi)
        t = np.where(reachable, np.maximum(lb_hat - A_hat @ v, 0.0), 0.0)
        if stop_in_box and np.any(t > t_stop + 2.0 * tol + 1e-9):
            return None
        return v


def _inside(v: np.ndarray, pairs) -> bool:
    """lo_j <= v_j <= hi_j for every joint (a loop over floats: cheaper than
    numpy calls on 7 joints; False for NaN)."""
    for x, (lo_j, hi_j) in zip(v.tolist(), pairs, strict=True):
        if not lo_j <= x <= hi_j:
            return False
    return True


def _max_violation(A: np.ndarray, slack: np.ndarray) -> float:
    """``max_i max(0, -slack_i) / ||b_i||`` over the rows with b_i != 0."""
    norms = np.sqrt(np.einsum("ij,ij->i", A, A))
    reachable = norms > _UNREACHABLE_ROW
    if not reachable.any():
        return 0.0
    return float(np.max(np.maximum(-slack[reachable], 0.0) / norms[reachable]))


class _Relaxation:
    """Stage 1 of the relaxation, built once per workspace: ``min 1/2
    ||t||^2`` over (v, t) s.t. ``A_hat v + t >= lb_hat``, ``0 <= t <= cap``,
    ``lo <= v <= hi``."""

    def __init__(self, n, m):
        self.prog = MathematicalProgram()
        self.v = self.prog.NewContinuousVariables(n, "v")
        self.t = self.prog.NewContinuousVariables(m, "t")
        self.prog.AddQuadraticCost(np.eye(m), np.zeros(m), self.t, is_convex=True)
        self.A = np.zeros((m, n + m), order="F")
        self.A[:, n:] = np.eye(m)
        self.rows = self.prog.AddLinearConstraint(
            self.A, np.zeros(m), np.full(m, np.inf), np.concatenate([self.v, self.t])
        ).evaluator()
        self.caps = self.prog.AddBoundingBoxConstraint(
            np.zeros(m), np.full(m, np.inf), self.t
        ).evaluator()
        self.box = self.prog.AddBoundingBoxConstraint(
            np.full(n, -np.inf), np.full(n, np.inf), self.v
        ).evaluator()
        self.solver = ClarabelSolver()
        self.result = MathematicalProgramResult()


class _Workspace:
    """Per-context scratch: the model's kinematics, the rows and the QP."""

    def __init__(self, plant, points, n, m, solver):
        self.terms = RobotTerms(plant, points)
        self.zero = np.zeros(n)
        self.eye = np.eye(n)
        self.A = np.zeros((m, n), order="F")
        self.lb = np.zeros(m)
        self.e = np.zeros(m)
        self.drift = np.zeros(m)
        self.alpha = 0.0
        sl = _slices(n, m)
        self.diag = np.zeros(sl["_size"].start)
        self.h = self.diag[sl["h"]]
        self.hdot = self.diag[sl["hdot"]]
        self.active = self.diag[sl["active"]]
        self.margin = self.diag[sl["margin"]]
        self.nominal = self.diag[sl["nominal_velocity"]]
        self.qp = WorkingSetQP(n, m, solver)
        self.relaxation = None  # built at the first relaxed tick
        self.rows_solved = self.rounds = 0
        self._args = (plant, points, n, m, solver)

    def __deepcopy__(self, memo):
        return _Workspace(*self._args)


def AddVelocitySafetyFilter(
    *,
    builder: DiagramBuilder,
    plant: MultibodyPlant,
    nominal_velocity: OutputPort,
    barriers: Sequence,
    schedule: GainSchedule,
    period_s: float = 1e-3,
    controller_plant: MultibodyPlant | None = None,
    state: OutputPort | None = None,
    safe_velocity: InputPort | None = None,
    name: str = "velocity_safety_filter",
    **options,
) -> VelocitySafetyFilter:
    """Adds a :class:`VelocitySafetyFilter` to ``builder`` and connects it.

    ``state`` (default ``plant.get_state_output_port()``; a ``positions``
    port with ``positions_input=True``) goes to its ``state`` input,
    ``nominal_velocity`` (e.g. ``DifferentialInverseKinematicsSystem``'s
    commanded velocity) to its ``nominal_velocity``, and its
    ``safe_velocity`` to ``safe_velocity`` when given (else left for you:
    integrate it for a position servo). Moving obstacles' ports are left to
    connect. ``options`` are the filter's other keywords (``curvature_bound``,
    ``velocity_limits``, ``acceleration_limit``, ``weights``,
    ``positions_input``, ``solver``, ``active_tolerance``), forwarded as
    given.
    """
    dut = builder.AddNamedSystem(
        name,
        VelocitySafetyFilter(
            plant=controller_plant if controller_plant is not None else plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            **options,
        ),
    )
    builder.Connect(
        state if state is not None else plant.get_state_output_port(),
        dut.get_state_input_port(),
    )
    builder.Connect(nominal_velocity, dut.get_nominal_velocity_input_port())
    if safe_velocity is not None:
        builder.Connect(dut.get_safe_velocity_output_port(), safe_velocity)
    return dut


__all__ = [
    "QP_RELAXED",
    "QP_SOLVED",
    "STOP_CERTIFIED",
    "STOP_UNCERTIFIED",
    "AddVelocitySafetyFilter",
    "VelocitySafetyFilter",
    "chain_curvature_bound",
]
