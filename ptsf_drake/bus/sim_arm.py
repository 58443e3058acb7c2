"""A simulated arm behind the bus, as a driver behaves: status out, the last
command applied, and its own watchdog.

:class:`SimArm` is a Drake diagram stepped one period at a time::

    command bytes --checked--> PandaCommandReceiver --torque--> DriverController
                                                                    |  actuation
    lcmt_panda_status <-- PandaStatusSender <-- q, v, tau <-- MultibodyPlant

pydrake's ``PandaCommandReceiver`` (``PandaControlMode.kTorque`` or
``kVelocity``) reads the command message and ``PandaStatusSender`` writes the
status; the plant is discrete (the Panda: ``MakePandaPlant``).
:class:`DriverController` is drake-franka-driver's torque mode
(franka_driver.cc, ``DoTorqueControl``; docs/hardware.md), which the receiver
does not do:

- it applies the last valid command, plus gravity compensation (the Panda's
  FCI adds it), clipped to the effort limits;
- a command whose utime is more than ``expire_s`` before the arm's clock
  (the driver's ``--expire_sec``, 0.05 s in its README's torque example), or
  no command yet, engages the driver's "gravity compensation and damping
  controller", ``g(q) - K_d v`` (the watchdog: the guard killed, the bus
  cut);
- with ``mode="velocity"`` it takes velocity commands instead and servoes
  them stiffly, as the FCI's joint velocity control does (emulated here, an
  idealization: the torque that reaches ``v_cmd`` in ``VELOCITY_SERVO_STEPS``
  periods, ``M (v_cmd - v) / (k dt) + C v + g``, its acceleration scaled
  down as a whole where the torque would pass the effort limits); an expired
  command is a zero velocity (the driver's velocity mode resets it to zero).

A malformed command (does not decode, not of the arm's mode, wrong joint
count, NaN) is counted and never reaches the receiver, which would throw
inside the simulator on a wrong size; the real driver throws too, ends its
control loop and runs the robot's automatic error recovery (the arm stops).

Its status utime is its own clock: the plant's time plus ``utime0`` (the wall
clock in microseconds for the process, as the driver's ``system_clock``);
``PandaStatusSender`` stamps the plant's time, and :meth:`SimArm.Status`
adds ``utime0`` and the driver's mode fields.
"""

import numpy as np
from drake import lcmt_panda_command, lcmt_panda_status
from pydrake.manipulation import (
    PandaCommandReceiver,
    PandaControlMode,
    PandaStatusSender,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.lcm import _Serializer_
from pydrake.systems.primitives import ConstantVectorSource, Demultiplexer

from ptsf_drake.bus.messages import (
    CONTROL_MODE_TORQUE,
    CONTROL_MODE_VELOCITY,
    DecodeTorqueCommand,
    DecodeVelocityCommand,
    MalformedMessageError,
)
from ptsf_drake.errors import ConfigurationError

VELOCITY_SERVO_STEPS = 2
"""The velocity servo's time constant, in periods (module docstring)."""

_NO_COMMAND = -np.inf  # the command utime input before any command


def _ScaledToFit(m_a, bias, effort) -> float:
    """The largest s in [0, 1] with ``|s m_a + bias| <= effort``: the servo's
    acceleration scaled as a whole, its direction kept (a torque clipped
    joint by joint would couple the joints and spin up the light wrist)."""
    s = 1.0
    for m, b, e in zip(m_a, bias, effort, strict=True):
        if m > 0.0:
            s = min(s, (e - b) / m)
        elif m < 0.0:
            s = min(s, (-e - b) / m)
    return max(s, 0.0)


class DriverController(LeafSystem):
    """The driver's torque (module docstring): the receiver's command and
    its utime in, the actuation out.

    Inputs ``commanded`` (n: the receiver's torque or velocity),
    ``command_utime`` (1: the command's utime, -inf for none), ``state``
    (2n: the plant's q, v). Outputs ``actuation`` (n) and ``watchdog`` (1:
    1 when the gravity-and-damping controller acts, else 0). The arm's clock
    is ``utime0 + 1e6 t``.
    """

    def __init__(self, plant, *, kd, effort, expire_us, utime0, mode):
        super().__init__()
        self._plant = plant
        self._plant_context = plant.CreateDefaultContext()
        self.n = n = plant.num_velocities()
        self._kd = np.asarray(kd, dtype=float)
        self._effort = np.asarray(effort, dtype=float)
        self._expire_us = int(expire_us)
        self._utime0 = int(utime0)
        self._velocity = mode == "velocity"
        self._servo_s = VELOCITY_SERVO_STEPS * plant.time_step()
        self._commanded = self.DeclareVectorInputPort("commanded", n)
        self._utime = self.DeclareVectorInputPort("command_utime", 1)
        self._state = self.DeclareVectorInputPort("state", 2 * n)
        self.DeclareVectorOutputPort("actuation", n, self._CalcActuation)
        self.DeclareVectorOutputPort("watchdog", 1, self._CalcWatchdog)

    def _Expired(self, context) -> bool:
        now = self._utime0 + round(context.get_time() * 1e6)
        return now - self._utime.Eval(context)[0] > self._expire_us

    def _CalcWatchdog(self, context, output: BasicVector):
        output.SetAtIndex(0, 1.0 if self._Expired(context) else 0.0)

    def _CalcActuation(self, context, output: BasicVector):
        x = self._state.Eval(context)
        v = x[self.n :]
        plant, pc = self._plant, self._plant_context
        plant.SetPositionsAndVelocities(pc, x)
        g = -plant.CalcGravityGeneralizedForces(pc)
        if self._Expired(context):
            tau = g - self._kd * v
        elif self._velocity:
            accel = (self._commanded.Eval(context) - v) / self._servo_s
            m_a = plant.CalcMassMatrix(pc) @ accel
            bias = plant.CalcBiasTerm(pc) + g
            tau = _ScaledToFit(m_a, bias, self._effort) * m_a + bias
        else:
            tau = self._commanded.Eval(context) + g
        output.SetFromVector(np.clip(tau, -self._effort, self._effort))


class SimArm:
    """The arm (module docstring).

    Args:
        plant: a finalized discrete plant, one actuator per joint, not yet in
            a diagram (``MakePandaPlant``).
        q0: the initial positions.
        kd: the watchdog's damping gains (N m s/rad).
        expire_s: a command older than this (by its utime) has expired.
        utime0: the arm clock's microseconds at plant time 0.
        mode: ``torque`` or ``velocity`` (the commands it takes).
    """

    def __init__(
        self,
        plant,
        q0,
        *,
        kd,
        expire_s: float = 0.05,
        utime0: int = 0,
        mode: str = "torque",
    ):
        if plant.time_step() <= 0:
            raise ConfigurationError(
                f"the arm's plant must be discrete (time_step={plant.time_step()})"
            )
        if not expire_s > 0:
            raise ConfigurationError(f"expire_s={expire_s!r} must be > 0 (s)")
        if mode not in ("torque", "velocity"):
            raise ConfigurationError(f"mode={mode!r} must be 'torque' or 'velocity'")
        self.mode = mode
        velocity = mode == "velocity"
        self._decode = DecodeVelocityCommand if velocity else DecodeTorqueCommand
        self._control_mode = CONTROL_MODE_VELOCITY if velocity else CONTROL_MODE_TORQUE
        self.plant = plant
        self.n = n = plant.num_velocities()
        self.period_s = plant.time_step()
        self.kd = np.asarray(kd, dtype=float)
        self.expire_us = round(expire_s * 1e6)
        self.utime0 = int(utime0)
        self.effort = np.array(
            [
                plant.get_joint_actuator(i).effort_limit()
                for i in plant.GetJointActuatorIndices()
            ]
        )

        builder = DiagramBuilder()
        builder.AddSystem(plant)
        receiver = builder.AddSystem(
            PandaCommandReceiver(
                n, PandaControlMode.kVelocity if velocity else PandaControlMode.kTorque
            )
        )
        driver = builder.AddSystem(
            DriverController(
                plant,
                kd=self.kd,
                effort=self.effort,
                expire_us=self.expire_us,
                utime0=self.utime0,
                mode=mode,
            )
        )
        sender = builder.AddSystem(PandaStatusSender(n))
        demux = builder.AddSystem(Demultiplexer([n, n]))
        zeros = builder.AddSystem(ConstantVectorSource(np.zeros(n)))
        state = plant.get_state_output_port()
        builder.Connect(state, demux.get_input_port())
        builder.Connect(state, driver.GetInputPort("state"))
        builder.Connect(
            demux.get_output_port(0), receiver.GetInputPort("position_measured")
        )
        builder.Connect(receiver.get_output_port(0), driver.GetInputPort("commanded"))
        builder.Connect(
            driver.GetOutputPort("actuation"), plant.get_actuation_input_port()
        )
        for name, source in (
            ("position_commanded", demux.get_output_port(0)),
            ("position_measured", demux.get_output_port(0)),
            ("velocity_commanded", zeros.get_output_port()),
            ("velocity_measured", demux.get_output_port(1)),
            ("acceleration_commanded", zeros.get_output_port()),
            ("torque_commanded", driver.GetOutputPort("actuation")),
            ("torque_measured", driver.GetOutputPort("actuation")),
            ("torque_external", zeros.get_output_port()),
        ):
            builder.Connect(source, sender.GetInputPort(name))
        builder.ExportInput(receiver.GetInputPort("lcmt_panda_command"), "command")
        builder.ExportInput(driver.GetInputPort("command_utime"), "command_utime")
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.plant_context = plant.GetMyMutableContextFromRoot(self.context)
        self._driver_context = driver.GetMyContextFromRoot(self.context)
        self._sender_context = sender.GetMyContextFromRoot(self.context)
        self._actuation = driver.GetOutputPort("actuation")
        self._watchdog = driver.GetOutputPort("watchdog")
        self._status_port = sender.get_output_port(0)
        self._command_serializer = _Serializer_[lcmt_panda_command]()
        self._status_serializer = _Serializer_[lcmt_panda_status]()
        self._command_value = self._command_serializer.CreateDefaultValue()
        self._command_port = self.diagram.GetInputPort("command")
        self._command_port.FixValue(self.context, self._command_value)
        self._utime_port = self.diagram.GetInputPort("command_utime")
        self._utime_port.FixValue(self.context, [_NO_COMMAND])
        self._command_utime = None
        plant.SetPositions(self.plant_context, np.asarray(q0, dtype=float))
        self.simulator.Initialize()
        self.malformed = 0
        self.watchdog_ticks = 0  # steps under the gravity-and-damping controller
        self.commanded_ticks = 0
        self.last_torque = np.zeros(n)  # the full torque applied
        self.last_watchdog = True
        self.last_command_age_us = None  # the applied command's age (arm clock)

    @property
    def time(self) -> float:
        """The plant's time (s)."""
        return self.context.get_time()

    @property
    def utime(self) -> int:
        return self.utime0 + round(self.context.get_time() * 1e6)

    @property
    def q(self) -> np.ndarray:
        return self.plant.GetPositions(self.plant_context).copy()

    @property
    def v(self) -> np.ndarray:
        return self.plant.GetVelocities(self.plant_context).copy()

    def Status(self) -> lcmt_panda_status:
        """The status message of the present state (``PandaStatusSender``'s,
        on the arm's clock)."""
        value = self._status_port.EvalAbstract(self._sender_context)
        msg = lcmt_panda_status.decode(self._status_serializer.Serialize(value))
        msg.utime = msg.robot_utime = self.utime
        msg.control_mode = self._control_mode
        msg.robot_mode = lcmt_panda_status.kMove
        msg.control_command_success_rate = 1.0
        return msg

    def OnCommand(self, data: bytes) -> None:
        """A message on the command channel (its bytes): checked, then given
        to the receiver; a malformed one is counted and dropped."""
        try:
            utime, _ = self._decode(data, self.n)
        except MalformedMessageError:
            self.malformed += 1
            return
        self._command_serializer.Deserialize(data, self._command_value)
        self._command_port.FixValue(self.context, self._command_value)
        self._utime_port.FixValue(self.context, [float(utime)])
        self._command_utime = utime

    def gravity(self) -> np.ndarray:
        return -self.plant.CalcGravityGeneralizedForces(self.plant_context)

    def Step(self) -> None:
        """One period under the present command (or the watchdog's)."""
        context = self._driver_context
        self.last_watchdog = bool(self._watchdog.Eval(context)[0])
        self.last_torque = self._actuation.Eval(context).copy()
        if self.last_watchdog:
            self.watchdog_ticks += 1
            self.last_command_age_us = None
        else:
            self.commanded_ticks += 1
            self.last_command_age_us = self.utime - self._command_utime
        self.simulator.AdvanceTo(self.context.get_time() + self.period_s)
