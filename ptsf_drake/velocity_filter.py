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
``lambda_i >= max(0, -phi''(s)) / |v|^2`` over the step (``curvature_bound``:
by default computed for every row from the plant and the row,
:func:`~ptsf_drake.barriers.curvature.row_curvature_bounds`), and ``mu_i =
(dt / 2) lambda_i v_max^2`` with ``v_max`` the largest ``|v|`` of the tick's
box, the row gives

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
faster than the row allows). Otherwise, the engine's least-violation
relaxation (``engine/relaxation.py``, the torque filter's too), with the
stop as its reference point (``qp_status`` 3):

1. ``t* = argmin ||t||^2`` over (v, t) s.t. ``b_i' v / ||b_i|| + t_i >= lb_i
   / ||b_i||``, ``t >= 0``, v in the tick's box (velocity limits and
   acceleration bound), and, when the box holds v = 0, ``t_i <=`` the stop's
   violation ``max(lb_i, 0) / ||b_i||`` (Clarabel: the cost is only
   semidefinite);
2. v = the QP (closest to v_nom, weighted) with each row relaxed by ``t*_i``
   (and a tolerance of 1e-9 (1 + |lb_i / ||b_i|||)), in the box.

With weights, both stages work in ``u = W^(1/2) v`` (the QP's variable), so
``t_i`` is measured with the weighted rows.

Its ``max_violation`` (``max_i t_i``, units of h/s per unit of ``||b_i||``:
m/s for a distance) is never worse than the stop's on any row when the box
holds v = 0. If a violated row has ``b_i = 0`` or a stage fails, the stop is
kept (``qp_status`` 2: no guarantee for the tick).

**A position servo** (``docs/velocity.md``, "Safe where the arm is"). With
``set_point_input``, the filter reads a servo's set point q_d (the integral
of its command) on ``set_point`` and the measured arm on its state port; with
``tracking_error_rad`` = e_bar (``|q_j - q_d,j| <= e_bar_j``, the servo's
tracking bound, assumed), each row is enforced on q_d for ``h_i - delta_i``
(``b_i' v >= -alpha (h_i - delta_i) - e_i + mu_i``), delta_i the row's
tracking margin (``barriers/lipschitz.py``), so that h_i >= 0 at the measured
arm. The diagnostics report h at the measured state (``h_measured``), the
rows violated there (``measured_violation``; ``qp_status`` 4 when the QP
solved) and ``max_j |q_j - q_d,j| / e_bar_j``.

Rows come from the same barriers and blocks as the torque filter's
(``barriers/blocks.py``, at ``v = 0``: ``A = b``, h and e), and the tick is
the same engine's (``engine/``: :class:`~ptsf_drake.engine.FilterEngine` with
a :class:`~ptsf_drake.engine.VelocityLevel`): the same working-set QP,
relaxation, diagnostics and timing.
"""

import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import SolverInterface
from pydrake.systems.framework import (
    Context,
    DiagramBuilder,
    DiscreteValues,
    InputPort,
    OutputPort,
)
from pydrake.systems.primitives import Integrator, Multiplexer

from ptsf_drake.barriers.curvature import point_curvature_bound
from ptsf_drake.barriers.lipschitz import row_hessian_terms, row_tracking_margins
from ptsf_drake.engine import (
    QP_RELAXED,
    QP_SOLVED,
    QP_SOLVED_MEASURED_VIOLATION,
    FilterEngine,
    VelocityLevel,
)
from ptsf_drake.engine.diagnostics import (
    QP_FAILED_FEASIBLE_FALLBACK as STOP_CERTIFIED,
)
from ptsf_drake.engine.diagnostics import (
    QP_FAILED_UNCERTIFIED_FALLBACK as STOP_UNCERTIFIED,
)
from ptsf_drake.engine.objective import TaskSpaceObjective
from ptsf_drake.engine.options import curvature_bounds_of
from ptsf_drake.errors import ConfigurationError, UnsafeInitialStateError
from ptsf_drake.filter_system import FilterSystem
from ptsf_drake.schedules import GainSchedule

# STOP_CERTIFIED (1): the QP failed; v = 0 keeps every row (static obstacles).
# STOP_UNCERTIFIED (2): the QP failed; v = 0, but some row is not met.


#: kappa >= ``|v' (d2p/dq2) v| / |v|^2`` of a control point, for every q
#: (:func:`~ptsf_drake.barriers.curvature.point_curvature_bound`, V2 of
#: docs/velocity.md): the name 0.4 exported.
chain_curvature_bound = point_curvature_bound


TRACKING_MARGINS = ("local", "global")
"""The tracking margin's forms: ``"local"``, beta_i(q_d) from the row's
gradient at q_d (S8-S10; rows without a Hessian bound keep the global form),
and ``"global"``, the constant delta_i (S3)."""


def MakeVelocityEngine(
    *,
    plant: MultibodyPlant,
    barriers: Sequence,
    schedule: GainSchedule,
    period_s: float,
    curvature_bound=None,
    obstacle_region_m=None,
    kinks: str = "raise",
    tracking_error_rad=None,
    lipschitz_bound=None,
    tracking_margin: str = "local",
    **options,
) -> FilterEngine:
    """The velocity level's engine (no diagram): ``curvature_bound`` resolved
    to one lambda per row as :class:`VelocitySafetyFilter` does (None: computed
    by ``row_curvature_bounds``); with ``tracking_error_rad``, the rows'
    tracking margins (``row_tracking_margins``, ``lipschitz_bound`` the
    Lipschitz bounds of rows given) and, with ``tracking_margin="local"``,
    their Hessian bounds (``row_hessian_terms``); the other keywords
    ``VelocityLevel``'s and ``FilterEngine``'s."""
    barriers = list(barriers)
    if tracking_margin not in TRACKING_MARGINS:
        raise ConfigurationError(
            f"tracking_margin={tracking_margin!r} must be one of "
            f"{TRACKING_MARGINS} (docs/velocity.md, 'Safe where the arm is')"
        )
    if tracking_error_rad is not None:
        if tracking_margin == "local":
            options["tracking_hessian"] = row_hessian_terms(plant, barriers)
        options["tracking_margins"] = row_tracking_margins(
            plant,
            barriers,
            tracking_error_rad,
            given=lipschitz_bound,
            obstacle_region_m=obstacle_region_m,
        )
        options["tracking_error_rad"] = tracking_error_rad
    elif lipschitz_bound is not None:
        raise ConfigurationError(
            f"lipschitz_bound={lipschitz_bound!r} is used by the tracking "
            "margin only: give tracking_error_rad too (or leave it None)"
        )
    return FilterEngine(
        plant=plant,
        barriers=barriers,
        schedule=schedule,
        level=VelocityLevel,
        period_s=period_s,
        curvature_bounds=curvature_bounds_of(
            plant,
            barriers,
            curvature_bound,
            obstacle_region_m=obstacle_region_m,
            kinks=kinks,
        ),
        **options,
    )


class VelocitySafetyFilter(FilterSystem):
    """The PTSf / ESf on a joint-velocity command (the module docstring).

    .. pydrake_system::

        name: VelocitySafetyFilter
        input_ports:
        - state (or positions)
        - set_point (with set_point_input)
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
    of the command when the QP failed; 0 when it solved), ``h_measured`` (m:
    h at the state port's q), ``measured_violation`` (rows with
    ``h_measured < 0``; ``qp_status`` 4 when the QP solved),
    ``tracking_margin`` (m: delta_i) and ``tracking_error_ratio``.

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
        curvature_bound: lambda >= 0 of the margin (units of h per rad^2).
            None (default): computed for every row from the plant and the
            row (``row_curvature_bounds``; joint limits 0); a mapping
            ``{label or row index: lambda}``: those rows', the others
            computed; one number for every row not a joint limit, or one per
            barrier: yours. A bound of 0 gives the continuous-time row only:
            **no guarantee between samples**. A row whose bound cannot be
            computed raises ConfigurationError here, naming the row and the
            options that resolve it.
        obstacle_region_m: ``(center_m, radius_m)``, a ball that holds every
            moving obstacle's centre at all times; the computed bound of a
            moving shape other than a plane needs it.
        kinks: for the computed bound of a SceneGraph row whose robot
            geometry has edges or flat sides (Box, Capsule, Cylinder,
            Convex, Mesh): ``"raise"`` (default; no finite bound exists at
            the kinks) or ``"between"`` (the bound between them).
        velocity_limits: ``(lower, upper)`` per joint (rad/s; lower <= 0 <=
            upper; default: the plant's).
        acceleration_limit: optional a_max > 0 per joint (rad/s^2):
            ``|v - v_prev| <= a_max dt``, v_prev the last command.
        weights: optional W > 0 per joint (diagonal): the cost
            ``(v - v_nom)' W (v - v_nom)``.
        objective: optional :class:`~ptsf_drake.engine.objective.TaskSpaceObjective`
            (not with ``weights``): the cost ``|J_E (v - v_nom)|^2 + eps |v -
            v_nom|^2``, J_E the end effector's Jacobian at the filter's q.
            Use it when v_nom comes from a differential IK: the hand keeps
            its commanded motion along an obstacle (docs/velocity.md,
            "Arriving"). None: the joint-space cost.
        positions_input: read a ``positions`` port (n) instead of ``state``
            (2n; its velocities are not used).
        set_point_input: also read ``set_point`` (n), a position servo's
            q_d: the rows are enforced there; the state port is the
            measured arm (``h_measured``).
        tracking_error_rad: e_bar > 0 (one, or one per joint; rad), the
            servo's bound on ``|q_j - q_d,j|``; needs ``set_point_input``.
            None: no tracking margin (no guarantee at the measured arm).
        lipschitz_bound: ``{label or row index: c}``, the Lipschitz bound in
            q (one number or one per joint) of rows whose margin is not
            computed (``row_lipschitz_bounds``).
        tracking_margin: ``"local"`` (default): beta_i(q_d) = |b_i(q_d)| .
            e_bar + Lambda_i |e_bar|^2 / 2 and its rate over the tick
            (S8-S10), on the rows with a Hessian bound Lambda_i
            (``row_hessian_terms``), the global delta_i on the others;
            ``"global"``: delta_i on every row (S3). The diagnostic
            ``tracking_margin`` holds the margin in force.
        solver: the QP solver (default DAQP).
        active_tolerance: a row is active when its slack is below this times
            ``1 + |lb_i|``.
        record_timing: record the wall time of every tick and of its phases
            (:meth:`tick_durations_s`, :meth:`tick_phases_s`; 48 bytes a
            tick). Off by default, so that a long run's memory stays bounded.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers: Sequence,
        schedule: GainSchedule,
        period_s: float = 1e-3,
        curvature_bound: float | Sequence[float] | Mapping | None = None,
        obstacle_region_m: tuple[Sequence[float], float] | None = None,
        kinks: str = "raise",
        velocity_limits=None,
        acceleration_limit=None,
        weights=None,
        objective: TaskSpaceObjective | None = None,
        positions_input: bool = False,
        set_point_input: bool = False,
        tracking_error_rad: float | Sequence[float] | None = None,
        lipschitz_bound: Mapping | None = None,
        tracking_margin: str = "local",
        solver: SolverInterface | None = None,
        active_tolerance: float = 1e-6,
        record_timing: bool = False,
    ):
        super().__init__()
        if not isinstance(schedule, GainSchedule):
            raise TypeError(f"schedule={schedule!r} must be a GainSchedule")
        barriers = list(barriers)
        engine = MakeVelocityEngine(
            plant=plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            curvature_bound=curvature_bound,
            obstacle_region_m=obstacle_region_m,
            kinks=kinks,
            tracking_error_rad=tracking_error_rad,
            lipschitz_bound=lipschitz_bound,
            tracking_margin=tracking_margin,
            solver=solver,
            active_tolerance=active_tolerance,
            record_timing=record_timing,
            velocity_limits=velocity_limits,
            acceleration_limit=acceleration_limit,
            weights=weights,
            objective=objective,
        )
        self._level = level = engine.level
        n = level.n
        self._positions_input = bool(positions_input)
        if self._positions_input:
            self._q_port = self.DeclareVectorInputPort("positions", n)
        else:
            self._q_port = self.DeclareVectorInputPort("state", 2 * n)
        self._set_point_port = None
        if set_point_input:
            self._set_point_port = self.DeclareVectorInputPort("set_point", n)
        elif tracking_error_rad is not None:
            raise ConfigurationError(
                f"tracking_error_rad={tracking_error_rad!r} bounds |q - q_d| of a "
                "servo following a set point q_d: give set_point_input=True "
                "(the filter then reads q_d on 'set_point' and the measured "
                "arm on its state port)"
            )
        self._v_nom_port = self.DeclareVectorInputPort("nominal_velocity", n)
        self._DeclareFilter(engine, level.period_s, "safe_velocity")

    # ---- ports and properties ----------------------------------------------

    def get_state_input_port(self) -> InputPort:
        """The ``state`` port (or ``positions``, with ``positions_input``)."""
        return self._q_port

    def get_nominal_velocity_input_port(self) -> InputPort:
        return self._v_nom_port

    def get_set_point_input_port(self) -> InputPort:
        """The ``set_point`` port (q_d; with ``set_point_input``)."""
        if self._set_point_port is None:
            raise ConfigurationError(
                "this VelocitySafetyFilter has no set_point port; construct it "
                "with set_point_input=True"
            )
        return self._set_point_port

    @property
    def tracking_error_rad(self) -> np.ndarray | None:
        """e_bar per joint (rad), or None."""
        e = self._level.tracking_error_rad
        return None if e is None else e.copy()

    @property
    def tracking_margins(self) -> np.ndarray:
        """delta_i per row (S3, units of h; 0 without ``tracking_error_rad``):
        ``h_i(q_d) >= delta_i`` keeps ``h_i(q) >= 0``, the global form (the
        local margin at q_d: the ``tracking_margin`` diagnostic)."""
        return self._level.tracking_margins.copy()

    @property
    def local_tracking_rows(self) -> np.ndarray:
        """Which rows are on the local tracking margin (S8; bool per row)."""
        local = self._level._local
        return np.zeros(self._m, bool) if local is None else local.copy()

    def get_safe_velocity_output_port(self) -> OutputPort:
        return self._output_port

    @property
    def velocity_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._level.velocity_limits

    @property
    def curvature_bounds(self) -> np.ndarray:
        """lambda_i of every row (0 for a joint limit)."""
        return self._level.curvature_bounds.copy()

    @property
    def acceleration_limit(self) -> np.ndarray | None:
        a = self._level.acceleration_limit
        return None if a is None else a.copy()

    @property
    def weights(self) -> np.ndarray | None:
        w = self._level.weights
        return None if w is None else w.copy()

    @property
    def objective(self) -> TaskSpaceObjective | None:
        return self._level.objective

    def CalcRows(self, t: float, q: np.ndarray, context: Context | None = None):
        """(A, lb, h, e) at (t, q): the rows ``A v >= lb``, h and e = dh/dt
        (with the margin of the velocity limits' box). With ``context``, its
        obstacle parameters and motion inputs. For tests and analysis."""
        return self._engine.CalcRows(t, q, None, self._ContextRows(context))

    # ---- the tick --------------------------------------------------------------

    def _read(self, context):
        """(the rows' q: q_d or the state port's, the measured state or None,
        v_nom)."""
        x = self._q_port.Eval(context)
        v_nom = self._v_nom_port.Eval(context)
        if self._set_point_port is None:
            if not (math.isfinite(x.sum()) and math.isfinite(v_nom.sum())):
                self._RaiseNonFinite(
                    context, ((self._q_port, x), (self._v_nom_port, v_nom))
                )
            return x, None, v_nom
        q_d = self._set_point_port.Eval(context)
        if not math.isfinite(x.sum() + v_nom.sum() + q_d.sum()):
            self._RaiseNonFinite(
                context,
                (
                    (self._q_port, x),
                    (self._set_point_port, q_d),
                    (self._v_nom_port, v_nom),
                ),
            )
        return q_d, x, v_nom

    def _Initialize(self, context, discrete_state: DiscreteValues):
        self._CheckMotionConnected(context)  # once: connections do not change
        x, _, _ = self._read(context)
        if self._m:
            A, _, h, _ = self._engine.CalcRows(
                context.get_time(), x[: self._n], None, self._EvalRows(context)
            )
            delta = self._level.TrackingMargins(A, h)
            try:
                self._CheckInitialRows(h - delta)
            except UnsafeInitialStateError as e:
                if not delta.any():
                    raise
                raise UnsafeInitialStateError(
                    f"{e} (h here is h(q_d) minus the row's tracking margin "
                    "delta: the set point must start farther than the margin; "
                    "a smaller tracking_error_rad shrinks it)"
                ) from None
        return self._Update(context, discrete_state)

    def _Update(self, context, discrete_state: DiscreteValues):
        """One tick of the engine (:meth:`FilterEngine.Tick`) into the state;
        the last command (the output's state) bounds the acceleration."""
        x, measured, v_nom = self._read(context)
        result = self._engine.Tick(
            self._workspace.Eval(context),
            self._EvalRows(context),
            context.get_time(),
            x,
            v_nom,
            failures=self._Failures(context),
            previous=context.get_discrete_state(self._output_index).get_value(),
            measured=measured,
        )
        return self._Store(discrete_state, result)


#: The keywords of ``VelocitySafetyFilter.__init__`` that
#: ``AddVelocitySafetyFilter`` forwards under the same name and with the same
#: default (besides ``barriers``, ``schedule`` and ``period_s``; ``plant`` is
#: ``controller_plant or plant``). A new filter keyword: add it to the
#: signature below and here (tests/test_velocity_filter.py checks both).
FORWARDED_OPTIONS = (
    "curvature_bound",
    "obstacle_region_m",
    "kinks",
    "velocity_limits",
    "acceleration_limit",
    "weights",
    "objective",
    "positions_input",
    "tracking_error_rad",
    "lipschitz_bound",
    "tracking_margin",
    "solver",
    "active_tolerance",
    "record_timing",
)

#: The keywords of ``VelocitySafetyFilter.__init__`` that
#: ``AddVelocitySafetyFilter`` sets from its own wiring: ``set_point_input``
#: (from ``set_point``).
WIRED_OPTIONS = ("set_point_input",)

SET_POINT_INTEGRATED = "integrate"
"""``AddVelocitySafetyFilter(set_point=...)``: integrate the safe velocity
into q_d here (an ``Integrator`` named ``"<name>_set_point"``)."""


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
    set_point: OutputPort | str | None = None,
    desired_state: InputPort | None = None,
    name: str = "velocity_safety_filter",
    curvature_bound: float | Sequence[float] | Mapping | None = None,
    obstacle_region_m: tuple[Sequence[float], float] | None = None,
    kinks: str = "raise",
    velocity_limits=None,
    acceleration_limit=None,
    weights=None,
    objective: TaskSpaceObjective | None = None,
    positions_input: bool = False,
    tracking_error_rad: float | Sequence[float] | None = None,
    lipschitz_bound: Mapping | None = None,
    tracking_margin: str = "local",
    solver: SolverInterface | None = None,
    active_tolerance: float = 1e-6,
    record_timing: bool = False,
) -> VelocitySafetyFilter:
    """Adds a :class:`VelocitySafetyFilter` to ``builder`` and connects it.

    Args:
        builder: the builder holding ``plant``.
        plant: the simulated (or real) plant, finalized.
        nominal_velocity: the port of the commanded velocity to filter (e.g.
            ``DifferentialInverseKinematicsSystem``'s), one per joint.
        barriers, schedule, period_s: as the filter's.
        controller_plant: the model the filter computes with (default:
            ``plant``, right when it holds only the robot).
        state: connected to the filter's ``state`` (default
            ``plant.get_state_output_port()``; a ``positions`` port with
            ``positions_input=True``).
        safe_velocity: where the safe velocity goes, when given (else left
            for you, or integrated here with ``set_point="integrate"``).
        set_point: a position servo's set point q_d (docs/velocity.md, "Safe
            where the arm is"): the filter certifies q_d with the tracking
            margin and reads the measured arm on ``state``.
            ``"integrate"``: the safe velocity integrated here into q_d (an
            ``Integrator`` named ``"<name>_set_point"``, its default value
            the plant's default positions); an output port: your q_d (the
            integral of the safe velocity); None (default): no servo, the
            filter's command moves ``state`` itself.
        desired_state: with ``set_point``, a PD servo's ``desired_state``
            port (``plant.get_desired_state_input_port(model)``): connected
            to ``(q_d, v_safe)``.
        name: the filter's name in the diagram.
        curvature_bound, obstacle_region_m, kinks, velocity_limits,
            acceleration_limit, weights, objective, positions_input,
            tracking_error_rad, lipschitz_bound, tracking_margin, solver,
            active_tolerance, record_timing: passed to
            ``VelocitySafetyFilter`` as they are (same defaults: the curvature
            bound computed for every row). ``set_point`` needs
            ``tracking_error_rad`` (e_bar per joint, rad;
            ``ptsf_drake.servo.pd_tracking_estimate`` estimates one from the
            PD gains).

    Refused (ConfigurationError, with the reason): a command integrated
    into a set point that the filter does not read (``safe_velocity`` an
    ``Integrator``'s input, no ``set_point``): it would certify a state its
    command does not move; and the reverse, a ``set_point`` that is not the
    integral of its command, or is the port ``state`` reads too.

    Moving obstacles' ports are left to connect.

    Returns:
        The filter, already added and connected.
    """
    options = locals()
    state = state if state is not None else plant.get_state_output_port()
    _check_wiring(
        plant, state, safe_velocity, set_point, desired_state, tracking_error_rad
    )
    dut = builder.AddNamedSystem(
        name,
        VelocitySafetyFilter(
            plant=controller_plant if controller_plant is not None else plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            set_point_input=set_point is not None,
            **{key: options[key] for key in FORWARDED_OPTIONS},
        ),
    )
    builder.Connect(state, dut.get_state_input_port())
    builder.Connect(nominal_velocity, dut.get_nominal_velocity_input_port())
    v_safe = dut.get_safe_velocity_output_port()
    n = v_safe.size()
    if isinstance(set_point, str):
        integrator = builder.AddNamedSystem(f"{name}_set_point", Integrator(n))
        integrator.set_default_integral_value(dut.engine.plant.GetDefaultPositions())
        builder.Connect(v_safe, integrator.get_input_port())
        set_point = integrator.get_output_port()
    if set_point is not None:
        builder.Connect(set_point, dut.get_set_point_input_port())
    if desired_state is not None:
        mux = builder.AddNamedSystem(f"{name}_desired_state", Multiplexer([n, n]))
        builder.Connect(set_point, mux.get_input_port(0))
        builder.Connect(v_safe, mux.get_input_port(1))
        builder.Connect(mux.get_output_port(), desired_state)
    if safe_velocity is not None:
        builder.Connect(v_safe, safe_velocity)
    return dut


def _same_port(a, b) -> bool:
    return a.get_system() is b.get_system() and a.get_index() == b.get_index()


class ServoWiringWarning(UserWarning):
    """A velocity filter that certifies a servo's set point, not the arm."""


def _check_wiring(
    plant, state, safe_velocity, set_point, desired_state, tracking
) -> None:
    """Refuses a filter whose command does not move the q it certifies
    (:func:`AddVelocitySafetyFilter`)."""
    servoed = any(
        plant.get_joint_actuator(i).has_controller()
        for i in plant.GetJointActuatorIndices()
    )
    integrated = safe_velocity is not None and isinstance(
        safe_velocity.get_system(), Integrator
    )
    if isinstance(set_point, str):
        if set_point != SET_POINT_INTEGRATED:
            raise ConfigurationError(
                f"set_point={set_point!r} must be {SET_POINT_INTEGRATED!r}, an "
                "output port (your q_d) or None"
            )
        if integrated:
            raise ConfigurationError(
                "set_point='integrate' integrates the safe velocity here, and "
                "safe_velocity is an Integrator's input too: the command would "
                "be integrated twice; pass set_point=<that integrator's output "
                "port> instead"
            )
    elif set_point is None:
        if integrated:
            q_d = safe_velocity.get_system().get_output_port()
            reads_q_d = _same_port(state, q_d)
            if reads_q_d and not servoed:
                return  # the integrator is the arm (q' = v): it reads q itself
            if reads_q_d:
                warnings.warn(
                    "the filter reads q_d, the integral of its command, and the "
                    "plant's joints are PD-servoed: it certifies the set point "
                    "q_d, not the arm, which trails q_d through its servo; pass "
                    "set_point=<the integrator's output port>, "
                    "tracking_error_rad and state=<the measured state> for a "
                    "guarantee at the arm",
                    ServoWiringWarning,
                    stacklevel=3,
                )
                return
            raise ConfigurationError(
                "safe_velocity is an Integrator's input, so the command moves "
                "its output q_d (a servo's set point), and the filter reads "
                + (
                    "q_d only: it certifies the set point, not the arm, which "
                    "trails q_d through its servo"
                    if reads_q_d
                    else "a state the command does not move directly (the arm "
                    "follows q_d with the servo's lag, and h at the arm is "
                    "not what the command changes)"
                )
                + "; pass set_point=<the integrator's output port> (or "
                "set_point='integrate' and desired_state=...) with "
                "tracking_error_rad, and state=<the measured state>"
            )
        if desired_state is not None:
            raise ConfigurationError(
                "desired_state is a servo's set point port: give set_point too"
            )
    else:
        if _same_port(set_point, state):
            raise ConfigurationError(
                "set_point and state are the same port: the filter needs the "
                "measured arm on state (e.g. plant.get_state_output_port()) "
                "and q_d on set_point"
            )
        if safe_velocity is not None:
            source = set_point.get_system()
            if not (
                integrated
                and isinstance(source, Integrator)
                and source is safe_velocity.get_system()
            ):
                raise ConfigurationError(
                    "set_point is not the integral of the filter's command: "
                    "safe_velocity must be the input of the Integrator whose "
                    "output is set_point (else the filter certifies a q_d its "
                    "command does not move)"
                )
    if set_point is not None and tracking is None:
        raise ConfigurationError(
            "set_point needs tracking_error_rad: a bound on |q_j - q_d,j| per "
            "joint (rad) of the servo, from a calibration run (the "
            "tracking_error_ratio diagnostic) with a safety factor, or "
            "ptsf_drake.servo.pd_tracking_estimate(plant, ...) from the PD gains"
        )


__all__ = [
    "QP_RELAXED",
    "QP_SOLVED",
    "QP_SOLVED_MEASURED_VIOLATION",
    "SET_POINT_INTEGRATED",
    "STOP_CERTIFIED",
    "STOP_UNCERTIFIED",
    "WIRED_OPTIONS",
    "AddVelocitySafetyFilter",
    "MakeVelocityEngine",
    "ServoWiringWarning",
    "TaskSpaceObjective",
    "VelocitySafetyFilter",
    "chain_curvature_bound",
]
