"""Putting the safety filter into an existing diagram in one call.

your controller --tau_nom--> SafetyFilter --tau_safe--> plant actuation
                                  ^                          |
                                  +--------- state ----------+
"""

from collections.abc import Sequence

from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import SolverInterface
from pydrake.systems.framework import DiagramBuilder, InputPort, OutputPort

from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import GainSchedule

#: The keywords of ``SafetyFilter.__init__`` that ``AddSafetyFilter`` forwards
#: under the same name and with the same default (besides ``barriers``,
#: ``schedule`` and ``period_s``; ``plant`` is ``controller_plant or plant``).
#: A new ``SafetyFilter`` keyword: add it to the signature below and here
#: (tests/test_wiring.py checks that the two lists agree with the filter's).
FORWARDED_OPTIONS = (
    "solver",
    "active_tolerance",
    "record_timing",
    "margin_rad_s2",
    "torque_limits",
)


def AddSafetyFilter(
    *,
    builder: DiagramBuilder,
    plant: MultibodyPlant,
    nominal_torque: OutputPort,
    barriers: Sequence,
    schedule: GainSchedule,
    period_s: float = 1e-3,
    controller_plant: MultibodyPlant | None = None,
    state: OutputPort | None = None,
    actuation: InputPort | None = None,
    name: str = "safety_filter",
    disturbance_torque: OutputPort | None = None,
    nominal_acceleration: OutputPort | None = None,
    solver: SolverInterface | None = None,
    active_tolerance: float = 1e-6,
    record_timing: bool = False,
    margin_rad_s2: float = 0.0,
    torque_limits: tuple[Sequence[float], Sequence[float]] | None = None,
    implicit_damping_step_s: float | None = None,
) -> SafetyFilter:
    """Adds a :class:`SafetyFilter` between a controller and the plant.

    Connects ``state`` (default: ``plant.get_state_output_port()``) to the
    filter's ``state``, ``nominal_torque`` (your controller's torque output) to
    its ``nominal_torque`` and its ``safe_torque`` to ``actuation`` (default:
    ``plant.get_actuation_input_port()``). Do not also connect your
    controller to the plant. A moving obstacle's port (``"<name>_motion"``,
    ``get_motion_input_port(name)``) is left for you to connect.

    Args:
        builder: the builder holding ``plant`` and your controller.
        plant: the simulated (or real) plant, a ``MultibodyPlant`` in
            ``builder``; finalized.
        nominal_torque: the output port of your controller, one torque per
            actuator (for a plant whose actuation matrix is the identity, a
            generalized force such as ``InverseDynamicsController``'s).
        barriers: ``PointBarrier`` s and ``JointLimitBarrier`` s.
        schedule: ``PrescribedTimeSchedule`` (PTSf) or ``ExponentialSchedule``
            (ESf).
        period_s: the filter's sampling period (a zero-order hold).
        controller_plant: the model the filter computes with: finalized,
            fully actuated, holding only the robot (default: ``plant``
            itself, which is right when the plant holds only the robot).
        state: the port holding ``[q; v]`` of the robot (default: the plant's
            whole state).
        actuation: where the safe torque goes (default: the plant's actuation
            input port).
        name: the filter's name in the diagram.
        disturbance_torque: connected to the filter's ``disturbance_torque``
            input when given (an estimate dhat, one per velocity, e.g. a
            ``DisturbanceObserver``'s output; ``SafetyFilter``).
        nominal_acceleration: connected to the filter's
            ``nominal_acceleration`` input when given (the nu_nom that
            ``nominal_torque`` was computed from).
        solver, active_tolerance, record_timing, margin_rad_s2,
            torque_limits: passed to ``SafetyFilter`` as they are (its
            docstring; same defaults). A bad value raises the filter's
            ``ConfigurationError``.
        implicit_damping_step_s: the time step h of the plant, which
            integrates the joint damping D implicitly when discrete: the
            filter's eqs. 27-28 then use ``M + h D`` (``SafetyFilter``).
            None: ``plant.time_step()`` (0 for a continuous plant).

    Returns:
        The filter, already added and connected.
    """
    options = locals()
    dut = builder.AddNamedSystem(
        name,
        SafetyFilter(
            plant=controller_plant if controller_plant is not None else plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            implicit_damping_step_s=(
                plant.time_step()
                if implicit_damping_step_s is None
                else implicit_damping_step_s
            ),
            **{key: options[key] for key in FORWARDED_OPTIONS},
        ),
    )
    builder.Connect(
        state if state is not None else plant.get_state_output_port(),
        dut.get_state_input_port(),
    )
    builder.Connect(nominal_torque, dut.get_nominal_torque_input_port())
    if disturbance_torque is not None:
        builder.Connect(disturbance_torque, dut.get_disturbance_torque_input_port())
    if nominal_acceleration is not None:
        builder.Connect(nominal_acceleration, dut.get_nominal_acceleration_input_port())
    builder.Connect(
        dut.get_safe_torque_output_port(),
        actuation if actuation is not None else plant.get_actuation_input_port(),
    )
    return dut
