"""A simulated arm behind the bus, as a driver behaves: status out, the last
command applied, and its own watchdog.

:class:`SimArm` steps a discrete Drake plant (the Panda: ``MakePandaPlant``)
one period at a time. It mimics drake-franka-driver's torque mode
(franka_driver.cc, ``DoTorqueControl``; docs/hardware.md):

- it applies the last valid torque command, plus gravity compensation (the
  Panda's FCI adds it), clipped to the effort limits;
- a command whose utime is more than ``expire_s`` before the arm's clock
  (the driver's ``--expire_sec``, 0.05 s in its README's torque example), or
  no command yet, engages the driver's "gravity compensation and damping
  controller", ``g(q) - K_d v`` (the watchdog: the guard killed, the bus
  cut);
- with ``mode="velocity"`` it takes velocity commands instead and servoes
  them stiffly, as the FCI's joint velocity control does (emulated here, an
  idealization: the torque that reaches ``v_cmd`` in ``VELOCITY_SERVO_STEPS``
  periods, ``M (v_cmd - v) / (k dt) + C v + g``); an expired command is a
  zero velocity (the driver's velocity mode resets it to zero);
- a malformed command (not of the arm's mode, wrong joint count, NaN) is
  counted and ignored here; the real driver throws, ends its control loop and
  runs the robot's automatic error recovery (the arm stops).

Its status utime is its own clock: the plant's time plus ``utime0`` (the wall
clock in microseconds for the process, as the driver's ``system_clock``).
"""

import numpy as np
from pydrake.systems.analysis import Simulator

from ptsf_drake.bus.messages import (
    DecodeTorqueCommand,
    DecodeVelocityCommand,
    MalformedMessageError,
    StatusMessage,
)
from ptsf_drake.errors import ConfigurationError

VELOCITY_SERVO_STEPS = 2
"""The velocity servo's time constant, in periods (module docstring)."""


class SimArm:
    """The arm (module docstring).

    Args:
        plant: a finalized discrete plant, one actuator per joint.
        q0: the initial positions.
        kd: the watchdog's damping gains (N m s/rad).
        expire_s: a command older than this (by its utime) has expired.
        utime0: the arm clock's microseconds at plant time 0.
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
        self._decode = (
            DecodeVelocityCommand if mode == "velocity" else DecodeTorqueCommand
        )
        self.plant = plant
        self.n = plant.num_velocities()
        self.period_s = plant.time_step()
        self.kd = np.asarray(kd, dtype=float)
        self.expire_us = round(expire_s * 1e6)
        self.utime0 = int(utime0)
        self.simulator = Simulator(plant)
        self.context = self.simulator.get_mutable_context()
        plant.SetPositions(self.context, np.asarray(q0, dtype=float))
        self._port = plant.get_actuation_input_port()
        self._port.FixValue(self.context, np.zeros(self.n))
        effort = np.array(
            [
                plant.get_joint_actuator(i).effort_limit()
                for i in plant.GetJointActuatorIndices()
            ]
        )
        self.effort = effort
        self.simulator.Initialize()
        self._command = None  # (utime, torque)
        self.malformed = 0
        self.watchdog_ticks = 0  # steps under the gravity-and-damping controller
        self.commanded_ticks = 0
        self.last_torque = np.zeros(self.n)  # the full torque applied
        self.last_watchdog = True
        self.last_command_age_us = None  # the applied command's age (arm clock)

    @property
    def utime(self) -> int:
        return self.utime0 + round(self.context.get_time() * 1e6)

    @property
    def q(self) -> np.ndarray:
        return self.plant.GetPositions(self.context).copy()

    @property
    def v(self) -> np.ndarray:
        return self.plant.GetVelocities(self.context).copy()

    def Status(self):
        """The status message of the present state."""
        return StatusMessage(self.utime, self.q, self.v, self.last_torque)

    def OnCommand(self, data: bytes) -> None:
        """A message on the command channel (its bytes)."""
        try:
            self._command = self._decode(data, self.n)
        except MalformedMessageError:
            self.malformed += 1

    def gravity(self) -> np.ndarray:
        return -self.plant.CalcGravityGeneralizedForces(self.context)

    def Step(self) -> None:
        """One period under the present command (or the watchdog's)."""
        q_v = self.context
        g = self.gravity()
        cmd = self._command
        if cmd is None or self.utime - cmd[0] > self.expire_us:
            self._command = None
            tau = g - self.kd * self.plant.GetVelocities(q_v)
            self.watchdog_ticks += 1
            self.last_watchdog = True
        elif self.mode == "velocity":
            v = self.plant.GetVelocities(q_v)
            M = self.plant.CalcMassMatrix(q_v)
            accel = (cmd[1] - v) / (VELOCITY_SERVO_STEPS * self.period_s)
            tau = M @ accel + self.plant.CalcBiasTerm(q_v) + g
            self.commanded_ticks += 1
            self.last_watchdog = False
        else:
            tau = cmd[1] + g
            self.commanded_ticks += 1
            self.last_watchdog = False
        self.last_command_age_us = (
            None if self.last_watchdog else self.utime - self._command[0]
        )
        tau = np.clip(tau, -self.effort, self.effort)
        self.last_torque = tau
        self._port.FixValue(self.context, tau)
        self.simulator.AdvanceTo(self.context.get_time() + self.period_s)
