r"""The paper's Baxter study with a velocity-commanded arm (``--command velocity``).

    reference --> velocity nominal --v_nom--> VelocitySafetyFilter --v_safe-->
        integrator --q_cmd--+--> plant's PD actuators (desired_state) --> arm
        v_safe -------------+
        arm state --> servo feedforward (gravity, joint damping) --> actuation
        measured state --> nominal and filter

**The nominal** (:class:`~ptsf_drake.nominal.PrescribedTimeVelocityController`)
is the parabolic reference's velocity plus a prescribed-time kinematic
tracking term, the first stage (eq. 12) of the torque study's nominal::

    v_nom = qdot_d - k m(t) (q - q_d),    m the saturated mu2 (eq. 9),

with the torque study's k (``nominal_k``), ``mu2_max`` and blend, so that a
perfectly followed ``v_nom`` has ``e(t) = e(0) exp(k T (1 - mu1(t)))``
(eq. 32 at relative degree 1).

**The filter** is a :class:`~ptsf_drake.velocity_filter.VelocitySafetyFilter`
on the torque study's barriers (the scenario's sphere and table on the tool;
joint limits with ``joint_limits``), with the relative-degree-1 gains of the
same schedule (PTSf ``c m(t)``, ESf ``rho``), the plant's velocity limits
(1.5 rad/s on s0-e1, 4 rad/s on w0-w2), an acceleration bound of
:data:`ACCELERATION_LIMIT_RAD_S2` per joint, and its sampled-data margin
with the curvature bound :func:`curvature_bounds` (so h >= 0 also between
samples for the held command). The acceleration bound keeps that margin small:
it uses the tick's box ``v_prev +- a_max dt``, not the velocity limits.

**The servo.** The arm is the torque study's discrete plant with the plant's
own PD-controlled actuators (``JointActuator.set_controller_gains``): its
``desired_state`` input is ``(q_cmd, v_safe)``, ``q_cmd`` the held command
integrated every control period (a ``DiscreteTimeIntegrator`` started at
q(0)), and its actuation input is the feedforward a position-controlled arm's
servo applies: the gravity torque and the joint damping at the command
(``-tau_g(q) + D v_safe``, on the controller's model). Gains per joint: ``Kp
= M_jj omega^2``, ``Kd = 2 zeta omega M_jj`` at q(0), omega =
:data:`SERVO_BANDWIDTH_RAD_S`, zeta = 1. The filter and the nominal read the
measured state (the servo follows with a lag; the filter's rows are on the
arm's q, not on q_cmd).

:func:`simulate_velocity` returns the torque study's
:class:`~ptsf_drake.baxter.simulation.SimulationLog` (``tau_safe`` is the
plant's net actuation, ``tau_nominal`` the servo's feedforward) with the
velocity fields set; :func:`summarize_velocity` gives ``summary.json``'s
keys, with ``"command": "velocity"`` and the activation and jerk on the
velocity command (module constants below).
"""

import itertools
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable, PdControllerGains
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import (
    BasicVector,
    Diagram,
    DiagramBuilder,
    LeafSystem,
)
from pydrake.systems.primitives import (
    DiscreteTimeIntegrator,
    LogVectorOutput,
    Multiplexer,
)

from ptsf_drake.barriers import PlaneBarrier, SphereBarrier
from ptsf_drake.baxter.diagram import (
    AddMeasurementNoise,
    AddMovingObstacles,
    AddPayload,
    AddStudyFriction,
    MakeControllerPlant,
    make_barriers,
    make_filter_schedule,
    make_joint_limit_barriers,
    make_nominal_schedule,
)
from ptsf_drake.baxter.metrics import index_at, summarize
from ptsf_drake.baxter.model import TOOL_FRAME, AddBaxterPlantSceneGraph
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import SimulationLog, tool_positions
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.nominal import PrescribedTimeVelocityController
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import resolve_frame
from ptsf_drake.velocity_filter import VelocitySafetyFilter, chain_curvature_bound

COMMANDS = ("torque", "velocity")
"""How the study commands the arm: ``--command``."""

SERVO_BANDWIDTH_RAD_S = 40.0
"""omega of the PD servo (per joint ``Kp = M_jj omega^2``, ``Kd = 2 omega M_jj``)."""
ACCELERATION_LIMIT_RAD_S2 = 10.0
"""The filter's bound on ``|v - v_prev| / dt`` per joint."""
ACTIVATION_THRESHOLD_RAD_S = 1e-3
"""The filter counts as active once ``||v_safe - v_nom||`` exceeds this (the
torque study's 0.05 N m, for a velocity command)."""


def check_velocity_scenario(scenario: Scenario) -> Scenario:
    """Raises ConfigurationError for what the velocity study does not model."""
    scenario.validate()
    for name in ("robust", "torque_limits"):
        if getattr(scenario, name):
            raise ConfigurationError(
                f"{name}=True is for the torque-commanded arm (--command torque); "
                "the velocity study's servo is on the robot"
            )
    for key in ("boxes", "capsules", "cylinders", "moving_spheres"):
        if getattr(scenario, key):
            raise ConfigurationError(
                f"{key}: the velocity study bounds the curvature of spheres and "
                "planes only (curvature_bounds); use --command torque"
            )
    return scenario


# ---- the filter's curvature bound ------------------------------------------------


def _reach(plant: MultibodyPlant, point) -> tuple[np.ndarray, float]:
    """(o, r): the first joint's origin (fixed) and a bound r >= |p - o| of
    the control point over every q (the sum of the chain's fixed distances)."""
    frame = resolve_frame(plant, point.frame)
    context = plant.CreateDefaultContext()
    world = plant.world_frame()
    p = plant.CalcPointsPositions(
        context, frame, np.asarray(point.p_BQ_m, float).reshape(3, 1), world
    )[:, 0]
    origins = []
    body = frame.body()
    while body.index() != plant.world_body().index():
        joint = next(
            plant.get_joint(j)
            for j in plant.GetJointIndices()
            if plant.get_joint(j).child_body().index() == body.index()
        )
        if joint.num_velocities() == 1:
            origins.append(
                joint.frame_on_child().CalcPoseInWorld(context).translation()
            )
        body = joint.parent_body()
    origins.reverse()
    chain = [*origins, p]
    reach = sum(np.linalg.norm(b - a) for a, b in itertools.pairwise(chain))
    return origins[0], float(reach)


def curvature_bounds(plant: MultibodyPlant, barriers) -> list[float]:
    """lambda_i of each row (``VelocitySafetyFilter``'s ``curvature_bound``):
    ``kappa max |dh/dp|`` over the arm's reach, kappa the control point's
    :func:`~ptsf_drake.velocity_filter.chain_curvature_bound`.

    A sphere's ``h = |p - c|^2 - R^2`` has ``|dh/dp| = 2 |p - c| <= 2 (|o -
    c| + r)`` (:func:`_reach`) and a PSD Hessian; a plane's unit normal has
    ``|dh/dp| = 1``. Joint-limit rows are linear (the filter sets 0).
    """
    out = []
    for item in barriers:
        point = getattr(item, "point", None)
        if point is None:  # a joint limit
            out.append(0.0)
            continue
        kappa = chain_curvature_bound(plant, point)
        shape = item.barrier
        if type(shape) is SphereBarrier:
            origin, reach = _reach(plant, point)
            out.append(kappa * 2.0 * (np.linalg.norm(origin - shape.center_m) + reach))
        elif type(shape) is PlaneBarrier:
            out.append(kappa * float(np.linalg.norm(shape.normal)))
        else:
            raise ConfigurationError(
                f"curvature_bounds: {type(shape).__name__} {item.label!r} has no "
                "bound here (spheres and planes only)"
            )
    return out


# ---- the servo --------------------------------------------------------------------


def servo_gains(
    plant: MultibodyPlant, q: np.ndarray, omega: float = SERVO_BANDWIDTH_RAD_S
) -> dict[str, tuple[float, float]]:
    """``{joint name: (Kp, Kd)}``: ``M_jj(q) omega^2`` and ``2 omega M_jj(q)``
    on ``plant`` (finalized)."""
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    m = np.diag(plant.CalcMassMatrix(context))
    out = {}
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        if joint.num_velocities() == 1:
            mj = float(m[joint.velocity_start()])
            out[joint.name()] = (mj * omega**2, 2.0 * omega * mj)
    return out


class ServoFeedforward(LeafSystem):
    """The servo's feedforward torque ``B^-1 (-tau_g(q) + D v_cmd)``.

    .. pydrake_system::

        name: ServoFeedforward
        input_ports:
        - state
        - velocity_command
        output_ports:
        - torque

    ``tau_g`` is the gravity force of ``plant`` at the state's q, D its joint
    damping: what a position-controlled arm's servo compensates, so that its
    PD acts on the inertia alone.
    """

    def __init__(self, plant: MultibodyPlant):
        super().__init__()
        self._plant = plant
        self._context = plant.CreateDefaultContext()
        n = plant.num_velocities()
        self._n = n
        damping = np.zeros(n)
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.num_velocities() > 0:
                start = joint.velocity_start()
                damping[start : start + joint.num_velocities()] = (
                    joint.default_damping_vector()
                )
        self._damping = damping
        self._b_inv = np.linalg.inv(plant.MakeActuationMatrix())
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._v_port = self.DeclareVectorInputPort("velocity_command", n)
        self._torque_port = self.DeclareVectorOutputPort("torque", n, self._Calc)

    def _Calc(self, context, output: BasicVector):
        q = self._state_port.Eval(context)[: self._n]
        self._plant.SetPositions(self._context, q)
        g = self._plant.CalcGravityGeneralizedForces(self._context)
        tau = -g + self._damping * self._v_port.Eval(context)
        output.SetFromVector(self._b_inv @ tau)

    def get_state_input_port(self):
        return self._state_port

    def get_velocity_command_input_port(self):
        return self._v_port

    def get_torque_output_port(self):
        return self._torque_port


def AddVelocityStudyPlant(
    builder: DiagramBuilder, scenario: Scenario, gains: dict[str, tuple[float, float]]
) -> MultibodyPlant:
    """The torque study's discrete plant (``AddStudyPlant``) with PD-controlled
    actuators: ``gains[joint name] = (Kp, Kd)``."""
    plant, _ = AddBaxterPlantSceneGraph(builder, scenario.time_step_s)
    for index in plant.GetJointActuatorIndices():
        actuator = plant.get_joint_actuator(index)
        if not scenario.torque_saturation:
            actuator.set_effort_limit(np.inf)
        kp, kd = gains[actuator.joint().name()]
        actuator.set_controller_gains(PdControllerGains(p=kp, d=kd))
    if scenario.payload_kg > 0:
        AddPayload(plant, scenario.payload_kg)
    plant.Finalize()
    plant.SetDefaultPositions(
        np.asarray(scenario.q_start) + np.asarray(scenario.initial_offset_rad)
    )
    return plant


# ---- the diagram ----------------------------------------------------------------


@dataclass
class VelocityStudyDiagram:
    """The built velocity-mode loop and handles to its parts."""

    diagram: Diagram
    plant: MultibodyPlant
    controller_plant: MultibodyPlant
    reference: ParabolicReference
    nominal: PrescribedTimeVelocityController
    safety_filter: VelocitySafetyFilter
    integrator: DiscreteTimeIntegrator
    scenario: Scenario
    loggers: dict = field(default_factory=dict)

    def SetInitialState(self, root_context) -> None:
        """q(0) = ``q_start + initial_offset_rad``, v(0), and q_cmd(0) = q(0)."""
        sc = self.scenario
        q0 = np.asarray(sc.q_start) + np.asarray(sc.initial_offset_rad)
        plant_context = self.plant.GetMyMutableContextFromRoot(root_context)
        self.plant.SetPositions(plant_context, q0)
        self.plant.SetVelocities(plant_context, np.asarray(sc.initial_velocity_rad_s))
        self.integrator.set_integral_value(
            self.integrator.GetMyMutableContextFromRoot(root_context), q0
        )


def MakeVelocityStudyDiagram(scenario: Scenario | None = None) -> VelocityStudyDiagram:
    """Builds the velocity-mode closed loop of ``scenario`` (module docstring)."""
    scenario = check_velocity_scenario(scenario or Scenario())
    controller_plant = MakeControllerPlant(
        scenario.controller_damping_scale, scenario.controller_payload_kg
    )
    n = controller_plant.num_velocities()
    period = scenario.control_period_s
    builder = DiagramBuilder()
    gains = servo_gains(controller_plant, np.asarray(scenario.q_start))
    plant = AddVelocityStudyPlant(builder, scenario, gains)
    reference = builder.AddNamedSystem(
        "reference",
        ParabolicReference(
            q_start=scenario.q_start,
            q_apex=scenario.q_apex,
            q_goal=scenario.q_goal,
            duration_s=scenario.duration_s,
        ),
    )
    nominal = builder.AddNamedSystem(
        "nominal_velocity",
        PrescribedTimeVelocityController(
            num_positions=n, schedule=make_nominal_schedule(scenario)
        ),
    )
    barriers = make_barriers(scenario) + make_joint_limit_barriers(
        scenario, controller_plant
    )
    safety_filter = builder.AddNamedSystem(
        "safety_filter",
        VelocitySafetyFilter(
            plant=controller_plant,
            barriers=barriers,
            schedule=make_filter_schedule(scenario),
            period_s=period,
            curvature_bound=curvature_bounds(controller_plant, barriers)
            if barriers
            else 0.0,
            acceleration_limit=ACCELERATION_LIMIT_RAD_S2,
        ),
    )
    AddMovingObstacles(builder, scenario, safety_filter)
    measured_state, _ = AddMeasurementNoise(builder, scenario, plant)
    AddStudyFriction(builder, scenario, plant)
    integrator = builder.AddNamedSystem(
        "command_integrator", DiscreteTimeIntegrator(n, period)
    )
    desired = builder.AddNamedSystem("desired_state", Multiplexer([n, n]))
    feedforward = builder.AddNamedSystem(
        "servo_feedforward", ServoFeedforward(controller_plant)
    )
    v_safe = safety_filter.get_safe_velocity_output_port()
    builder.Connect(
        reference.get_desired_output_port(), nominal.get_desired_input_port()
    )
    builder.Connect(measured_state, nominal.get_state_input_port())
    builder.Connect(measured_state, safety_filter.get_state_input_port())
    builder.Connect(
        nominal.get_velocity_output_port(),
        safety_filter.get_nominal_velocity_input_port(),
    )
    builder.Connect(v_safe, integrator.get_input_port())
    builder.Connect(integrator.get_output_port(), desired.get_input_port(0))
    builder.Connect(v_safe, desired.get_input_port(1))
    arm = plant.get_joint_actuator(plant.GetJointActuatorIndices()[0]).joint()
    builder.Connect(
        desired.get_output_port(),
        plant.get_desired_state_input_port(arm.model_instance()),
    )
    builder.Connect(plant.get_state_output_port(), feedforward.get_state_input_port())
    builder.Connect(v_safe, feedforward.get_velocity_command_input_port())
    builder.Connect(
        feedforward.get_torque_output_port(), plant.get_actuation_input_port()
    )
    ports = {
        "state": plant.get_state_output_port(),
        "safe_velocity": v_safe,
        "diagnostics": safety_filter.get_diagnostics_output_port(),
        "actuation": plant.get_net_actuation_output_port(),
        "feedforward": feedforward.get_torque_output_port(),
        "q_command": integrator.get_output_port(),
    }
    loggers = {}
    for name, port in ports.items():
        loggers[name] = LogVectorOutput(port, builder, period)
        loggers[name].set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("ptsf_baxter_velocity")
    return VelocityStudyDiagram(
        diagram=diagram,
        plant=plant,
        controller_plant=controller_plant,
        reference=reference,
        nominal=nominal,
        safety_filter=safety_filter,
        integrator=integrator,
        scenario=scenario,
        loggers=loggers,
    )


# ---- the run and its log --------------------------------------------------------


def simulate_velocity(
    scenario: Scenario | None = None, *, progress=None
) -> SimulationLog:
    """Builds and runs the velocity-mode loop; the per-tick log (row k: the
    state at t_k and the command computed from it)."""
    study = MakeVelocityStudyDiagram(scenario)
    scenario = study.scenario
    simulator = Simulator(study.diagram)
    context = simulator.get_mutable_context()
    study.SetInitialState(context)
    period = scenario.control_period_s
    n_ticks = round(scenario.sim_duration_s / period)
    t_end = n_ticks * period
    wall_start = time.perf_counter()
    simulator.Initialize()
    if progress is None:
        simulator.AdvanceTo(t_end)
    else:
        for t in np.linspace(0.0, t_end, 101)[1:]:
            simulator.AdvanceTo(t)
            progress(min(t, scenario.sim_duration_s))
    wall = time.perf_counter() - wall_start
    return _collect(study, simulator, n_ticks, wall)


def _sigma_min(plant: MultibodyPlant, q: np.ndarray) -> np.ndarray:
    """sigma_min of the tool's translational Jacobian at each row of q."""
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(TOOL_FRAME)
    world = plant.world_frame()
    out = np.empty(len(q))
    for k, qk in enumerate(q):
        plant.SetPositions(context, qk)
        J = plant.CalcJacobianTranslationalVelocity(
            context, JacobianWrtVariable.kV, frame, np.zeros(3), world, world
        )
        out[k] = np.linalg.svd(J, compute_uv=False)[-1]
    return out


def _collect(study: VelocityStudyDiagram, simulator, n_ticks: int, wall: float):
    sc = study.scenario
    context = simulator.get_context()
    logs = {k: v.FindLog(context).data().T for k, v in study.loggers.items()}
    t_raw = study.loggers["state"].FindLog(context).sample_times()
    t = np.arange(n_ticks + 1) * sc.control_period_s
    if t_raw.shape != t.shape or not np.allclose(t_raw, t, atol=1e-9):
        raise RuntimeError(
            f"unexpected log times: {t_raw.size} samples, expected {t.size}"
        )
    n = study.plant.num_velocities()
    x, diag = logs["state"], logs["diagnostics"]
    sl = study.safety_filter.diagnostics_slices()
    refs = [study.reference.Evaluate(ti) for ti in t]
    q_d = np.array([r[0] for r in refs])
    q = x[:, :n]
    v_safe, v_nom = logs["safe_velocity"], diag[:, sl["nominal_velocity"]]
    barriers = study.safety_filter.barriers
    # The plant's (sampled) net actuation at t_k is that of its step from
    # t_(k-1): row k gets the torque applied from t_k to t_(k+1), as in the
    # torque study's log; the last row repeats the one before (the step after
    # the run is not simulated).
    actuation = np.vstack([logs["actuation"][1:], logs["actuation"][-1:]])
    return SimulationLog(
        t=t,
        q=q,
        v=x[:, n:],
        q_desired=q_d,
        v_desired=np.array([r[1] for r in refs]),
        vdot_desired=np.array([r[2] for r in refs]),
        tau_nominal=logs["feedforward"],
        tau_safe=actuation,
        h=diag[:, sl["h"]],
        hdot=diag[:, sl["hdot"]],
        active=diag[:, sl["active"]] > 0.5,
        qp_status=diag[:, sl["qp_status"]][:, 0].astype(int),
        delta_tau_norm=np.linalg.norm(actuation - logs["feedforward"], axis=1),
        sigma_min_J=_sigma_min(study.controller_plant, q) if barriers else np.zeros(0),
        p_tool=tool_positions(study.controller_plant, q),
        p_tool_desired=tool_positions(study.controller_plant, q_d),
        barrier_names=[b.label for b in barriers],
        qp_failures=int(diag[-1, sl["qp_failures"]][0]),
        wall_time_s=wall,
        tick_durations_s=np.zeros(0),
        scenario=sc,
        command="velocity",
        v_nominal=v_nom,
        v_safe=v_safe,
        q_command=logs["q_command"],
        margin=diag[:, sl["margin"]],
    )


# ---- the summary ----------------------------------------------------------------


def command_jerk(log: SimulationLog) -> tuple[np.ndarray, np.ndarray]:
    """The jerk of the commanded path: ``(v_safe[k+1] - 2 v_safe[k] +
    v_safe[k-1]) / dt^2`` at ``t[k]``, 1 <= k < K (rad/s^3)."""
    dt = log.scenario.control_period_s
    return log.t[1:-1], np.diff(log.v_safe, n=2, axis=0) / dt**2


def velocity_activation_time(log: SimulationLog, threshold=ACTIVATION_THRESHOLD_RAD_S):
    """First time ``||v_safe - v_nom||`` exceeds ``threshold``, or None."""
    above = np.flatnonzero(delta_v_norm(log) > threshold)
    return float(log.t[above[0]]) if above.size else None


def delta_v_norm(log: SimulationLog) -> np.ndarray:
    """``||v_safe - v_nom||`` per tick (rad/s)."""
    return np.linalg.norm(log.v_safe - log.v_nominal, axis=1)


def filter_acts(log: SimulationLog) -> np.ndarray:
    """Per :func:`command_jerk` tick k: does the filter act on one of the
    ticks k - 1, k, k + 1 it differences (``||v_safe - v_nom||`` above
    :data:`ACTIVATION_THRESHOLD_RAD_S`, or a row active)? The onset of a
    row, where the command's acceleration jumps, counts."""
    acts = delta_v_norm(log) > ACTIVATION_THRESHOLD_RAD_S
    if log.active.size:
        acts |= log.active.any(axis=1)
    return acts[:-2] | acts[1:-1] | acts[2:]


def summarize_velocity(log: SimulationLog) -> dict:
    """``summarize``'s keys for a velocity run, with ``"command": "velocity"``.

    Changed meanings: ``activation_time_s`` is the first tick with
    ``||v_safe - v_nom|| > ACTIVATION_THRESHOLD_RAD_S``; the jerk figures
    are of :func:`command_jerk`, over the ticks where the filter acts
    (:func:`filter_acts`; before T/2: ``peak_early_jerk_rad_s3``);
    ``max_abs_torque_nm`` is the plant's net actuation (PD and feedforward).
    Added: the largest command ``max_abs_velocity_rad_s`` per joint, the servo's lag
    ``max_servo_error_deg`` (``max |q - q_cmd|`` per joint) and
    ``max_margin`` (the largest sampled-data margin mu_i, units of h per s).
    """
    base = summarize(log, jerk=False)
    sc = log.scenario
    t_j, jerk = command_jerk(log)
    acts = filter_acts(log)
    early = acts & (t_j < 0.5 * sc.duration_s)
    k_T = index_at(log, sc.duration_s)
    out = {"filter": base.pop("filter"), "command": "velocity", **base}
    out.update(
        activation_time_s=velocity_activation_time(log),
        peak_early_jerk_rad_s3=(
            float(np.abs(jerk[early]).max()) if early.any() else None
        ),
        peak_active_jerk_rad_s3=float(np.abs(jerk[acts]).max()) if acts.any() else None,
        max_abs_velocity_rad_s=np.abs(log.v_safe).max(axis=0).tolist(),
        max_servo_error_deg=np.degrees(
            np.abs(log.q - log.q_command).max(axis=0)
        ).tolist(),
        final_servo_error_deg=np.degrees(log.q[k_T] - log.q_command[k_T]).tolist(),
        max_margin=float(log.margin.max()) if log.margin.size else 0.0,
    )
    scenario = out.pop("scenario")
    out["scenario"] = scenario
    return out
