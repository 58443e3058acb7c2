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

Rows come from the same barriers and blocks as the torque filter's
(``barriers/blocks.py``, at ``v = 0``: ``A = b``, h and e), and the tick is
the same engine's (``engine/``: :class:`~ptsf_drake.engine.FilterEngine` with
a :class:`~ptsf_drake.engine.VelocityLevel`): the same working-set QP,
relaxation, diagnostics and timing.
"""

import math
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

from ptsf_drake.barriers.curvature import point_curvature_bound
from ptsf_drake.engine import (
    QP_RELAXED,
    QP_SOLVED,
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
from ptsf_drake.filter_system import FilterSystem
from ptsf_drake.schedules import GainSchedule

# STOP_CERTIFIED (1): the QP failed; v = 0 keeps every row (static obstacles).
# STOP_UNCERTIFIED (2): the QP failed; v = 0, but some row is not met.


#: kappa >= ``|v' (d2p/dq2) v| / |v|^2`` of a control point, for every q
#: (:func:`~ptsf_drake.barriers.curvature.point_curvature_bound`, V2 of
#: docs/velocity.md): the name 0.4 exported.
chain_curvature_bound = point_curvature_bound


def MakeVelocityEngine(
    *,
    plant: MultibodyPlant,
    barriers: Sequence,
    schedule: GainSchedule,
    period_s: float,
    curvature_bound=None,
    obstacle_region_m=None,
    kinks: str = "raise",
    **options,
) -> FilterEngine:
    """The velocity level's engine (no diagram): ``curvature_bound`` resolved
    to one lambda per row as :class:`VelocitySafetyFilter` does (None: computed
    by ``row_curvature_bounds``), the other keywords ``VelocityLevel``'s and
    ``FilterEngine``'s."""
    barriers = list(barriers)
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
        self._v_nom_port = self.DeclareVectorInputPort("nominal_velocity", n)
        self._DeclareFilter(engine, level.period_s, "safe_velocity")

    # ---- ports and properties ----------------------------------------------

    def get_state_input_port(self) -> InputPort:
        """The ``state`` port (or ``positions``, with ``positions_input``)."""
        return self._q_port

    def get_nominal_velocity_input_port(self) -> InputPort:
        return self._v_nom_port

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
        x = self._q_port.Eval(context)
        v_nom = self._v_nom_port.Eval(context)
        if not (math.isfinite(x.sum()) and math.isfinite(v_nom.sum())):
            self._RaiseNonFinite(
                context, ((self._q_port, x), (self._v_nom_port, v_nom))
            )
        return x, v_nom

    def _Initialize(self, context, discrete_state: DiscreteValues):
        self._CheckMotionConnected(context)  # once: connections do not change
        x, _ = self._read(context)
        if self._m:
            _, _, h, _ = self._engine.CalcRows(
                context.get_time(), x[: self._n], None, self._EvalRows(context)
            )
            self._CheckInitialRows(h)
        return self._Update(context, discrete_state)

    def _Update(self, context, discrete_state: DiscreteValues):
        """One tick of the engine (:meth:`FilterEngine.Tick`) into the state;
        the last command (the output's state) bounds the acceleration."""
        x, v_nom = self._read(context)
        result = self._engine.Tick(
            self._workspace.Eval(context),
            self._EvalRows(context),
            context.get_time(),
            x,
            v_nom,
            failures=self._Failures(context),
            previous=context.get_discrete_state(self._output_index).get_value(),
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
    "solver",
    "active_tolerance",
    "record_timing",
)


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
    curvature_bound: float | Sequence[float] | Mapping | None = None,
    obstacle_region_m: tuple[Sequence[float], float] | None = None,
    kinks: str = "raise",
    velocity_limits=None,
    acceleration_limit=None,
    weights=None,
    objective: TaskSpaceObjective | None = None,
    positions_input: bool = False,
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
            for you: integrate it for a position servo).
        name: the filter's name in the diagram.
        curvature_bound, obstacle_region_m, kinks, velocity_limits,
            acceleration_limit, weights, objective, positions_input, solver,
            active_tolerance, record_timing: passed to
            ``VelocitySafetyFilter`` as they are (same defaults: the curvature
            bound computed for every row).

    Moving obstacles' ports are left to connect.

    Returns:
        The filter, already added and connected.
    """
    options = locals()
    dut = builder.AddNamedSystem(
        name,
        VelocitySafetyFilter(
            plant=controller_plant if controller_plant is not None else plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            **{key: options[key] for key in FORWARDED_OPTIONS},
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
    "MakeVelocityEngine",
    "TaskSpaceObjective",
    "VelocitySafetyFilter",
    "chain_curvature_bound",
]
