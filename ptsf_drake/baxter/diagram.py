"""The paper's closed loop as a Drake diagram, and its simulation.

    reference --> nominal controller --tau_nom--> safety filter --tau_safe--> plant
                       ^                             ^                         |
                       +---- measured state ---------+--- [velocity noise] ----+

    with ``robust``: measured state, tau_safe --> [observer] --dhat--> the
    nominal controller and the filter; with ``friction_nm``: the plant's
    state --> [friction] --> its applied generalized force.

Robustness studies (``Scenario`` fields): ``velocity_noise_std_rad_s`` inserts
a seeded :class:`~ptsf_drake.noise.VelocityNoise` between the plant's state
and the controller and filter; ``payload_kg`` adds a mass at the tool of
the simulated arm, ``controller_payload_kg`` one to the controller's model, and
``controller_damping_scale`` scales the joint damping of the controller's
model (model mismatch when they differ);
``torque_saturation`` clamps the plant's actuation at 50/15 N m;
``friction_nm`` adds unmodelled joint friction (:func:`AddStudyFriction`).

A real arm (docs/robustness.md): ``robust`` adds a
:class:`~ptsf_drake.disturbance.DisturbanceObserver` on the measured state
and the filter's torque, whose estimate enters the nominal controller and the
filter (:func:`AddStudyDisturbanceObserver`), the filter's margin and its
torque limits; ``torque_limits`` alone gives the filter the limits. The
filter's torque then never exceeds them, so the observer's ``applied_torque``
is the torque the plant applies, with or without ``torque_saturation``.

Simulation choice: the arm is a *discrete* ``MultibodyPlant`` (time step
``Scenario.time_step_s``, 1 ms by default; joint damping is integrated
implicitly), and the filter is a zero-order hold sampled every
``Scenario.control_period_s``. A continuous plant is stiff here (the wrist's
inertia of 5e-4 kg m^2 against 0.7 N m s/rad damping gives a 0.7 ms time
constant), which makes error-controlled integrators crawl. The same time
constant limits any 1 kHz zero-order-hold controller on the wrist joint w2:
over one period the damping brakes the joint while the held torque does not
follow, so only (1 - exp(-hD/M)) / (hD/M) = 54 % of a commanded acceleration is
realized there (42 %, 1 / (1 + hD/M), with the discrete plant's implicit
damping). w2 therefore tracks less tightly than the other joints; its error at
T halves with the step (0.05 deg at 1 ms, 0.025 deg at 0.5 ms). The tool point
lies on the w2 axis, so this does not move it. The figures
of the tool point do not move by more than 0.04 mm when the step is halved
(tests/test_nominal_and_steps.py).

Timing (measured, see tests/test_safety_filter.py): at each instant t_k
Drake's discrete MultibodyPlant advances x_k -> x_{k+1} before the other
discrete updates of that instant read its state port, so the filter's tick at
t_k sees x_{k+1}, and its torque drives the plant's very next step: there is no
transport delay, and the controller's clock (used for the gains and the
reference) runs one control period behind the state it sees. The logs of
:func:`simulate` are indexed by tick: row k holds the state at t_k and the
torque computed from it, which the plant applies from t_k to t_{k+1}.

:func:`MakeStudyDiagram` is a short sequence of pieces a notebook can call
one by one on its own ``DiagramBuilder``:

- :func:`AddStudyPlant`: the simulated arm and its SceneGraph;
- :func:`MakeControllerPlant`: the controller's model of the arm;
- :func:`AddReferenceAndController`: the reference and the nominal controller;
- :func:`AddStudySafetyFilter`: the filter, its barriers and gain schedule;
- :func:`AddMovingObstacles`: the paths of the moving spheres, into the filter;
- :func:`AddMeasurementNoise`: the measured state (with or without noise);
- :func:`AddStudyFriction`, :func:`AddStudyDisturbanceObserver`: unmodelled
  friction on the plant, and the robust configuration's observer;
- :func:`ConnectClosedLoop`: the wires between them;
- :func:`AddStudyLoggers`: the per-tick logs that
  :func:`~ptsf_drake.baxter.simulation.simulate` reads;
- :func:`~ptsf_drake.baxter.meshcat_scene.AddStudyVisualization`: Meshcat.

One built diagram serves every scenario of the same structure
(:func:`~ptsf_drake.baxter.scenario.structure_of`: all but the obstacles'
geometry and the initial state): :meth:`StudyDiagram.SetScenario` sets those
in a context, and :class:`StudyDiagramCache` keeps the diagrams of a sweep.
"""

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import SpatialInertia
from pydrake.solvers import SolverInterface
from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort
from pydrake.systems.primitives import (
    LogVectorOutput,
    TrajectorySource,
    VectorLogSink,
)

from ptsf_drake.barriers import PointBarrier, joint_limit_barriers
from ptsf_drake.baxter.meshcat_scene import AddStudyVisualization, StudyVisualization
from ptsf_drake.baxter.model import (
    TOOL_FRAME,
    AddBaxterPlantSceneGraph,
    AddBaxterRightArm,
)
from ptsf_drake.baxter.scenario import (
    Scenario,
    filter_config,
    make_obstacles,  # noqa: F401 (re-exported: tests, older callers)
    moving_sphere_barriers,
    moving_sphere_names,
    moving_sphere_path,
    scenario_obstacles,
    structure_of,
)
from ptsf_drake.config import (
    MakeObstacleBarriers,
    MakeSafetyFilterOptions,
    MakeSchedule,
)
from ptsf_drake.disturbance import DisturbanceObserver
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.friction import JointFriction, velocity_scale_floor
from ptsf_drake.noise import VelocityNoise
from ptsf_drake.nominal import PrescribedTimeController
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import ControlPoint, resolve_frame
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import GainSchedule, PrescribedTimeSchedule

# ---- what the scenario asks for ---------------------------------------------


def make_filter_schedule(scenario: Scenario) -> GainSchedule:
    """The filter's gains: PTSf (T, c, mu2_max) or ESf (rho), from
    :func:`~ptsf_drake.baxter.scenario.filter_config`."""
    return MakeSchedule(filter_config(scenario).schedule)


def make_nominal_schedule(scenario: Scenario) -> GainSchedule:
    """The nominal controller's gains: prescribed time with gain k, same clip."""
    return PrescribedTimeSchedule(
        T=scenario.duration_s,
        c=scenario.nominal_k,
        mu2_max=scenario.mu2_max,
        blend=scenario.mu2_blend,
    )


def make_barriers(scenario: Scenario) -> list[PointBarrier]:
    """Every obstacle on every control point (in :func:`make_obstacles` order,
    then the moving spheres)."""
    if scenario.filter == "none":
        return []
    shapes = MakeObstacleBarriers(filter_config(scenario).obstacles)
    shapes += moving_sphere_barriers(scenario)
    points = [
        ControlPoint(frame=cp.frame, p_BQ_m=tuple(cp.p_BQ_m))
        for cp in scenario.control_points
    ]
    many = len(points) > 1
    return [
        PointBarrier(
            barrier=shape,
            point=point,
            name=f"{shape.name}@{point.frame}#{j}" if many else shape.name,
        )
        for shape in shapes
        for j, point in enumerate(points)
    ]


def actuator_torque_limits(plant: MultibodyPlant) -> tuple[np.ndarray, np.ndarray]:
    """``(-effort, effort)`` of the plant's actuators, in actuator order (N m;
    Baxter's model: 50 N m on s0-e1, 15 N m on w0-w2)."""
    effort = np.array(
        [
            plant.get_joint_actuator(index).effort_limit()
            for index in plant.GetJointActuatorIndices()
        ]
    )
    return -effort, effort


def filter_torque_limits(scenario: Scenario, plant: MultibodyPlant):
    """The filter's ``torque_limits`` (:func:`actuator_torque_limits` of the
    controller's model) with ``scenario.torque_limits`` or ``robust``, else
    None."""
    if scenario.torque_limits or scenario.robust:
        return actuator_torque_limits(plant)
    return None


def friction_velocity_scales(scenario: Scenario, plant: MultibodyPlant) -> np.ndarray:
    """v_s per joint: ``friction_velocity_scale_rad_s``, raised to each joint's
    :func:`~ptsf_drake.friction.velocity_scale_floor` on ``plant`` (the
    simulated arm) at ``q_start``."""
    floor = velocity_scale_floor(
        plant=plant,
        friction_nm=scenario.friction_nm,
        time_step_s=scenario.time_step_s,
        q=np.asarray(scenario.q_start),
    )
    return np.maximum(scenario.friction_velocity_scale_rad_s, floor)


def make_joint_limit_barriers(scenario: Scenario, plant: MultibodyPlant) -> list:
    """The joint-limit rows when ``scenario.joint_limits`` is set."""
    limits = filter_config(scenario).joint_limits
    if limits is None:
        return []
    return joint_limit_barriers(plant, margin_rad=limits.margin_rad)


# ---- the plants ---------------------------------------------------------------


def AddStudyPlant(
    builder: DiagramBuilder, scenario: Scenario
) -> tuple[MultibodyPlant, SceneGraph]:
    """Adds the simulated arm and its SceneGraph to ``builder``; finalized.

    A discrete plant with step ``scenario.time_step_s``, carrying
    ``scenario.payload_kg`` at the tool, its actuation clamped at the model's
    effort limits only with ``scenario.torque_saturation``, and its default
    positions ``q_start + initial_offset_rad`` (v(0) is set by
    :meth:`StudyDiagram.SetInitialState`).
    """
    plant, scene_graph = AddBaxterPlantSceneGraph(builder, scenario.time_step_s)
    if not scenario.torque_saturation:
        for index in plant.GetJointActuatorIndices():
            plant.get_joint_actuator(index).set_effort_limit(np.inf)
    if scenario.payload_kg > 0:
        AddPayload(plant, scenario.payload_kg)
    plant.Finalize()
    plant.SetDefaultPositions(
        np.asarray(scenario.q_start) + np.asarray(scenario.initial_offset_rad)
    )
    return plant, scene_graph


def MakeControllerPlant(
    damping_scale: float = 1.0, payload_kg: float = 0.0
) -> MultibodyPlant:
    """The controller's model of the arm (continuous): its joint damping scaled
    by ``damping_scale`` (1: the simulated plant's), carrying ``payload_kg`` at
    the tool. Other values than the simulated plant's are model mismatch."""
    for name, value in (("damping_scale", damping_scale), ("payload_kg", payload_kg)):
        if not (np.isfinite(value) and value >= 0):
            raise ConfigurationError(f"{name}={value!r} must be finite and >= 0")
    plant = MultibodyPlant(time_step=0.0)
    AddBaxterRightArm(plant)
    if damping_scale != 1.0:
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.num_velocities() > 0:
                joint.set_default_damping_vector(
                    damping_scale * joint.default_damping_vector()
                )
    if payload_kg > 0:
        AddPayload(plant, payload_kg)
    plant.Finalize()
    return plant


def AddPayload(plant: MultibodyPlant, mass_kg: float) -> None:
    """Welds a payload (a solid 2-cm-radius ball of ``mass_kg``, centred at the
    tool point) to an unfinalized ``plant``."""
    body = plant.AddRigidBody(
        "payload",
        plant.AddModelInstance("payload"),
        SpatialInertia.SolidSphereWithMass(mass_kg, 0.02),
    )
    plant.WeldFrames(
        plant.GetFrameByName(TOOL_FRAME), body.body_frame(), RigidTransform()
    )


def _controller_plant(
    scenario: Scenario, controller_plant: MultibodyPlant | None, plant: MultibodyPlant
) -> MultibodyPlant:
    """``controller_plant``, checked against the scenario and the simulated
    ``plant``; by default the scenario's :func:`MakeControllerPlant`."""
    if controller_plant is None:
        controller_plant = MakeControllerPlant(
            scenario.controller_damping_scale, scenario.controller_payload_kg
        )
    elif (scenario.controller_damping_scale, scenario.controller_payload_kg) != (
        1.0,
        0.0,
    ):
        raise ConfigurationError(
            "controller_damping_scale and controller_payload_kg describe the "
            "default controller model; with an explicit controller_plant they "
            "must be 1 and 0"
        )
    for i, cp in enumerate(scenario.control_points):
        try:
            resolve_frame(controller_plant, cp.frame)
        except ConfigurationError as e:
            raise ConfigurationError(f"control_points[{i}]: {e}") from None
    n = plant.num_velocities()
    if controller_plant.num_velocities() != n:
        raise ConfigurationError(
            f"controller_plant has {controller_plant.num_velocities()} velocities; "
            f"the simulated plant has {n}"
        )
    return controller_plant


# ---- the controller and the filter --------------------------------------------


def AddReferenceAndController(
    builder: DiagramBuilder, scenario: Scenario, controller_plant: MultibodyPlant
) -> tuple[ParabolicReference, PrescribedTimeController]:
    """Adds the task's reference (A over B to C in T) and the prescribed-time
    nominal controller on ``controller_plant``, the reference's ``desired``
    output connected to the controller's ``desired`` input."""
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
        "nominal_controller",
        PrescribedTimeController(
            plant=controller_plant,
            schedule=make_nominal_schedule(scenario),
            record_timing=True,  # summary.json's and the bench's tick figures
        ),
    )
    # One stacked port (q_d, v_d, vdot_d): one Python callback and one port
    # evaluation a tick instead of four and three (docs/performance.md).
    builder.Connect(
        reference.get_desired_output_port(), nominal.get_desired_input_port()
    )
    return reference, nominal


def AddStudySafetyFilter(
    builder: DiagramBuilder,
    scenario: Scenario,
    controller_plant: MultibodyPlant,
    *,
    solver: SolverInterface | None = None,
) -> SafetyFilter:
    """Adds the scenario's filter (``safety_filter``), unconnected.

    The scenario's filter section is a ``SafetyFilterConfig``
    (:func:`~ptsf_drake.baxter.scenario.filter_config`): its schedule, period
    and options (margin, torque limits, timing) as ``ApplySafetyFilterConfig``
    makes them. Its barriers are :func:`make_barriers` (the config's
    obstacles on every control point and the moving spheres, labelled as the
    study does; none for ``filter: none``) and
    :func:`make_joint_limit_barriers`; ``solver`` is its QP solver (default
    DAQP).
    """
    config = filter_config(scenario)
    options = MakeSafetyFilterOptions(config, controller_plant)
    options["solver"] = solver
    return builder.AddNamedSystem(
        "safety_filter",
        SafetyFilter(
            plant=controller_plant,
            barriers=make_barriers(scenario)
            + make_joint_limit_barriers(scenario, controller_plant),
            schedule=MakeSchedule(config.schedule),
            period_s=config.period_s,
            **options,
        ),
    )


def AddStudyFriction(
    builder: DiagramBuilder, scenario: Scenario, plant: MultibodyPlant
) -> JointFriction | None:
    """With some ``scenario.friction_nm > 0``: a ``JointFriction`` on the
    ``plant``'s true state, driving its ``applied_generalized_force`` input
    (velocity scales: :func:`friction_velocity_scales`); else None."""
    if not any(f > 0 for f in scenario.friction_nm):
        return None
    friction = builder.AddNamedSystem(
        "friction",
        JointFriction(
            num_positions=plant.num_positions(),
            num_velocities=plant.num_velocities(),
            friction_nm=scenario.friction_nm,
            velocity_scale_rad_s=friction_velocity_scales(scenario, plant),
        ),
    )
    builder.Connect(plant.get_state_output_port(), friction.get_state_input_port())
    builder.Connect(
        friction.get_friction_torque_output_port(),
        plant.get_applied_generalized_force_input_port(),
    )
    return friction


def AddStudyDisturbanceObserver(
    builder: DiagramBuilder, scenario: Scenario, controller_plant: MultibodyPlant
) -> DisturbanceObserver | None:
    """With ``scenario.robust``: the generalized-momentum observer on
    ``controller_plant`` (gains ``observer_gains_per_s``, sampled every
    ``control_period_s``), unconnected; else None."""
    if not scenario.robust:
        return None
    return builder.AddNamedSystem(
        "disturbance_observer",
        DisturbanceObserver(
            plant=controller_plant,
            gain_per_s=filter_config(scenario).disturbance_observer.gain_per_s,
            period_s=scenario.control_period_s,
        ),
    )


def AddMovingObstacles(
    builder: DiagramBuilder, scenario: Scenario, safety_filter: SafetyFilter
) -> list[TrajectorySource]:
    """Adds each moving sphere's path (``<name>_path``, a ``TrajectorySource``
    of ``(c, cdot, cddot)``) and connects it to the filter's
    ``<name>_motion`` port (the filter of ``filter: none`` has none)."""
    sources = []
    for spec, name in zip(
        scenario.moving_spheres, moving_sphere_names(scenario), strict=True
    ):
        if scenario.filter == "none":
            continue
        source = builder.AddNamedSystem(
            f"{name}_path",
            TrajectorySource(
                moving_sphere_path(spec, scenario.sim_duration_s),
                output_derivative_order=2,
                zero_derivatives_beyond_limits=True,
            ),
        )
        builder.Connect(
            source.get_output_port(), safety_filter.get_motion_input_port(name)
        )
        sources.append(source)
    return sources


def AddMeasurementNoise(
    builder: DiagramBuilder, scenario: Scenario, plant: MultibodyPlant
) -> tuple[OutputPort, VelocityNoise | None]:
    """The measured state the controller and the filter see.

    With ``scenario.velocity_noise_std_rad_s > 0``, adds a seeded
    ``VelocityNoise`` on the ``plant``'s state and returns its output and the
    system; otherwise the plant's state port itself and None.
    """
    state = plant.get_state_output_port()
    if scenario.velocity_noise_std_rad_s <= 0:
        return state, None
    noise = builder.AddNamedSystem(
        "velocity_noise",
        VelocityNoise(
            num_positions=plant.num_positions(),
            num_velocities=plant.num_velocities(),
            std_rad_s=scenario.velocity_noise_std_rad_s,
            period_s=scenario.control_period_s,
            seed=scenario.noise_seed,
        ),
    )
    builder.Connect(state, noise.get_state_input_port())
    return noise.get_measured_state_output_port(), noise


def ConnectClosedLoop(
    builder: DiagramBuilder,
    *,
    plant: MultibodyPlant,
    measured_state: OutputPort,
    nominal: PrescribedTimeController,
    safety_filter: SafetyFilter,
    observer: DisturbanceObserver | None = None,
) -> None:
    """Wires the loop: the measured state into the controller and the filter,
    the controller's torque and acceleration into the filter, the filter's
    safe torque into the plant's actuation. With an ``observer``: the
    measured state and the safe torque into it, its estimate into the
    controller and the filter."""
    builder.Connect(measured_state, nominal.get_state_input_port())
    builder.Connect(measured_state, safety_filter.get_state_input_port())
    builder.Connect(
        nominal.get_torque_output_port(), safety_filter.get_nominal_torque_input_port()
    )
    # Same model: the filter takes nu_nom as computed instead of solving eq. 27.
    builder.Connect(
        nominal.get_acceleration_output_port(),
        safety_filter.get_nominal_acceleration_input_port(),
    )
    builder.Connect(
        safety_filter.get_safe_torque_output_port(), plant.get_actuation_input_port()
    )
    if observer is not None:
        builder.Connect(measured_state, observer.get_state_input_port())
        builder.Connect(
            safety_filter.get_safe_torque_output_port(),
            observer.get_applied_torque_input_port(),
        )
        dhat = observer.get_disturbance_torque_output_port()
        builder.Connect(dhat, nominal.get_disturbance_torque_input_port())
        builder.Connect(dhat, safety_filter.get_disturbance_torque_input_port())


def AddStudyLoggers(
    builder: DiagramBuilder,
    *,
    state: OutputPort,
    safety_filter: SafetyFilter,
    period_s: float,
    observer: DisturbanceObserver | None = None,
) -> dict[str, VectorLogSink]:
    """Logs, every ``period_s``, the true ``state``, the filter's safe torque
    and its diagnostics: ``{"state", "safe_torque", "diagnostics"}`` (and
    ``"disturbance_torque"`` with an ``observer``), named ``log_<key>``."""
    loggers = {
        "state": LogVectorOutput(state, builder, period_s),
        "safe_torque": LogVectorOutput(
            safety_filter.get_safe_torque_output_port(), builder, period_s
        ),
        "diagnostics": LogVectorOutput(
            safety_filter.get_diagnostics_output_port(), builder, period_s
        ),
    }
    if observer is not None:
        loggers["disturbance_torque"] = LogVectorOutput(
            observer.get_disturbance_torque_output_port(), builder, period_s
        )
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    return loggers


# ---- the whole study ------------------------------------------------------------


@dataclass
class StudyDiagram:
    """The built diagram and handles to its parts."""

    diagram: Diagram
    plant: MultibodyPlant
    controller_plant: MultibodyPlant
    reference: ParabolicReference
    nominal: PrescribedTimeController
    safety_filter: SafetyFilter
    scenario: Scenario
    loggers: dict = field(default_factory=dict)
    velocity_noise: VelocityNoise | None = None
    observer: DisturbanceObserver | None = None
    friction: JointFriction | None = None
    visualization: StudyVisualization | None = None

    def SetInitialState(self, root_context, scenario: Scenario | None = None):
        """Sets the plant's q(0) and v(0) from ``scenario`` (default: the
        diagram's): ``q_start + initial_offset_rad`` and
        ``initial_velocity_rad_s``."""
        scenario = scenario or self.scenario
        plant_context = self.plant.GetMyMutableContextFromRoot(root_context)
        self.plant.SetPositions(
            plant_context,
            np.asarray(scenario.q_start) + np.asarray(scenario.initial_offset_rad),
        )
        self.plant.SetVelocities(
            plant_context, np.asarray(scenario.initial_velocity_rad_s)
        )

    def SetScenario(self, root_context, scenario: Scenario) -> None:
        """Makes ``root_context`` run ``scenario`` on this diagram.

        Sets every obstacle's geometry in the filter's parameters
        (``SafetyFilter.SetObstacleParameters``) and the initial state
        (:meth:`SetInitialState`).

        Raises:
            ConfigurationError: ``scenario`` differs from the diagram's in
                something a context cannot change (``scenario.structure_of``;
                build a diagram for it), or a value is out of range.
        """
        scenario.validate()
        if structure_of(scenario) != self.structure:
            raise ConfigurationError(
                "the scenario differs from this diagram's in more than obstacle "
                "geometry and initial state (scenario.structure_of); build a "
                "diagram for it (MakeStudyDiagram)"
            )
        if scenario.filter != "none":
            sf = self.safety_filter
            filter_context = sf.GetMyMutableContextFromRoot(root_context)
            barriers = make_barriers(scenario)
            names = [o.name for o in scenario_obstacles(scenario)]
            names += moving_sphere_names(scenario)
            for name in names:
                shape = next(b.barrier for b in barriers if b.barrier.name == name)
                sf.SetObstacleParameters(filter_context, name, **shape.geometry())
        self.SetInitialState(root_context, scenario)

    @property
    def structure(self) -> str:
        """``structure_of(self.scenario)``: what this diagram fixes."""
        if self._structure is None:
            self._structure = structure_of(self.scenario)
        return self._structure

    _structure: str | None = field(default=None, init=False, repr=False)
    reference_logs: dict = field(default_factory=dict, init=False, repr=False)
    """The reference at the ticks of a run, by its ticks (``simulate`` fills it)."""


def MakeStudyDiagram(
    scenario: Scenario | None = None,
    *,
    controller_plant: MultibodyPlant | None = None,
    meshcat=None,
    solver: SolverInterface | None = None,
    default_view: bool = True,
) -> StudyDiagram:
    """Builds the closed loop of ``scenario`` (default: the paper's).

    Args:
        scenario: the run; validated here.
        controller_plant: the model the controller and the filter use
            (default: the same arm as the simulated plant, continuous, with
            the scenario's ``controller_damping_scale``).
        meshcat: if given, a ``MeshcatVisualizer`` and the study's scene
            are added for it (kept in ``visualization``).
        solver: the filter's QP solver (default DAQP).
        default_view: with ``meshcat``, set its default camera (False: keep
            the viewer's).
    """
    scenario = (scenario or Scenario()).validate()
    builder = DiagramBuilder()
    plant, scene_graph = AddStudyPlant(builder, scenario)
    controller_plant = _controller_plant(scenario, controller_plant, plant)
    reference, nominal = AddReferenceAndController(builder, scenario, controller_plant)
    safety_filter = AddStudySafetyFilter(
        builder, scenario, controller_plant, solver=solver
    )
    AddMovingObstacles(builder, scenario, safety_filter)
    measured_state, noise = AddMeasurementNoise(builder, scenario, plant)
    friction = AddStudyFriction(builder, scenario, plant)
    observer = AddStudyDisturbanceObserver(builder, scenario, controller_plant)
    ConnectClosedLoop(
        builder,
        plant=plant,
        measured_state=measured_state,
        nominal=nominal,
        safety_filter=safety_filter,
        observer=observer,
    )
    loggers = AddStudyLoggers(
        builder,
        state=plant.get_state_output_port(),
        safety_filter=safety_filter,
        period_s=scenario.control_period_s,
        observer=observer,
    )
    visualization = None
    if meshcat is not None:
        visualization = AddStudyVisualization(
            builder, scene_graph, meshcat, scenario, default_view=default_view
        )
    diagram = builder.Build()
    diagram.set_name("ptsf_baxter")
    return StudyDiagram(
        diagram=diagram,
        plant=plant,
        controller_plant=controller_plant,
        reference=reference,
        nominal=nominal,
        safety_filter=safety_filter,
        scenario=scenario,
        loggers=loggers,
        velocity_noise=noise,
        observer=observer,
        friction=friction,
        visualization=visualization,
    )


class StudyDiagramCache:
    """Built study diagrams, one per structure (``scenario.structure_of``).

    ``Get(scenario)`` returns a diagram that runs ``scenario`` once its
    context is set with :meth:`StudyDiagram.SetScenario` (``simulate(scenario,
    study=cache.Get(scenario))`` does it), building one only for a structure
    not seen among the last ``max_size``. Diagrams are built without
    Meshcat.
    """

    def __init__(self, max_size: int = 4):
        if not (isinstance(max_size, int) and max_size >= 1):
            raise ConfigurationError(f"max_size={max_size!r} must be an integer >= 1")
        self.max_size = max_size
        self._studies: OrderedDict[str, StudyDiagram] = OrderedDict()
        self.builds = 0
        """How many diagrams were built."""

    def Get(self, scenario: Scenario) -> StudyDiagram:
        key = structure_of(scenario.validate())
        study = self._studies.get(key)
        if study is None:
            study = MakeStudyDiagram(scenario)
            self.builds += 1
            self._studies[key] = study
            if len(self._studies) > self.max_size:
                self._studies.popitem(last=False)
        self._studies.move_to_end(key)
        return study
