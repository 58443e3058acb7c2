"""The Panda's LCM messages, decoded and checked, and the torque command.

``lcmt_panda_status`` (the driver's state, ``utime`` in microseconds of the
driver's wall clock) and ``lcmt_panda_command``. A torque command is what
drake-franka-driver's torque mode accepts (franka_driver.cc,
``DoTorqueControl``): ``control_mode_expected = CONTROL_MODE_TORQUE``, 7
torques and no positions or velocities; the driver throws on anything else.
"""

import math
from dataclasses import dataclass

import numpy as np
from drake import lcmt_panda_command, lcmt_panda_status

CONTROL_MODE_TORQUE = lcmt_panda_status.CONTROL_MODE_TORQUE  # 4 (PandaControlMode)
CONTROL_MODE_VELOCITY = lcmt_panda_status.CONTROL_MODE_VELOCITY  # 2


class MalformedMessageError(Exception):
    """A message the guard rejects; ``str(e)`` says why (one line), ``kind``
    what is wrong without the values (the key of the guard's counts)."""

    def __init__(self, why: str, kind: str | None = None):
        super().__init__(why)
        self.kind = why if kind is None else kind


@dataclass
class Status:
    """A checked status: its time and state."""

    utime: int
    q: np.ndarray
    v: np.ndarray


def _finite(values, what: str, n: int) -> np.ndarray:
    x = np.asarray(values, dtype=float)
    if x.shape != (n,):
        raise MalformedMessageError(
            f"{what} has {x.size} entries, not {n}", f"{what} count"
        )
    if not math.isfinite(float(x.sum())):
        raise MalformedMessageError(
            f"{what} is not finite: {x.tolist()}", f"{what} not finite"
        )
    return x


def DecodeStatus(data: bytes, n: int) -> Status:
    """The status in ``data`` (LCM bytes), checked: it decodes, has ``n``
    joints and finite q and v. Raises MalformedMessageError."""
    try:
        msg = lcmt_panda_status.decode(data)
    except Exception as e:  # LCM raises ValueError / struct.error
        raise MalformedMessageError(
            f"status does not decode: {e}", "status does not decode"
        ) from None
    if msg.num_joints != n:
        raise MalformedMessageError(
            f"status num_joints={msg.num_joints}, not {n}", "status num_joints"
        )
    q = _finite(msg.joint_position, "status joint_position", n)
    v = _finite(msg.joint_velocity, "status joint_velocity", n)
    return Status(int(msg.utime), q, v)


def DecodeTorqueCommand(data: bytes, n: int) -> tuple[int, np.ndarray]:
    """``(utime, torque)`` of a torque command in ``data``, checked as the
    driver checks it (module docstring) and finite. Raises MalformedMessageError."""
    try:
        msg = lcmt_panda_command.decode(data)
    except Exception as e:
        raise MalformedMessageError(
            f"command does not decode: {e}", "command does not decode"
        ) from None
    if msg.control_mode_expected != CONTROL_MODE_TORQUE:
        raise MalformedMessageError(
            f"command control_mode_expected={msg.control_mode_expected}, not "
            f"{CONTROL_MODE_TORQUE} (torque)",
            "command control_mode_expected",
        )
    if msg.num_joint_position or msg.num_joint_velocity:
        raise MalformedMessageError("a torque command carries positions or velocities")
    if msg.num_joint_torque != n:
        raise MalformedMessageError(
            f"command num_joint_torque={msg.num_joint_torque}, not {n}",
            "command num_joint_torque",
        )
    return int(msg.utime), _finite(msg.joint_torque, "command joint_torque", n)


def DecodeVelocityCommand(data: bytes, n: int) -> tuple[int, np.ndarray]:
    """``(utime, velocity)`` of a velocity command in ``data``, checked as
    drake-franka-driver's velocity mode checks it (``DoVelocityControl``:
    ``control_mode_expected = 2``, no positions or torques) and finite."""
    try:
        msg = lcmt_panda_command.decode(data)
    except Exception as e:
        raise MalformedMessageError(
            f"command does not decode: {e}", "command does not decode"
        ) from None
    if msg.control_mode_expected != CONTROL_MODE_VELOCITY:
        raise MalformedMessageError(
            f"command control_mode_expected={msg.control_mode_expected}, not "
            f"{CONTROL_MODE_VELOCITY} (velocity)",
            "command control_mode_expected",
        )
    if msg.num_joint_position or msg.num_joint_torque:
        raise MalformedMessageError("a velocity command carries positions or torques")
    if msg.num_joint_velocity != n:
        raise MalformedMessageError(
            f"command num_joint_velocity={msg.num_joint_velocity}, not {n}",
            "command num_joint_velocity",
        )
    return int(msg.utime), _finite(msg.joint_velocity, "command joint_velocity", n)


def VelocityCommand(utime: int, velocity) -> lcmt_panda_command:
    """A velocity command (``DecodeVelocityCommand``)."""
    msg = lcmt_panda_command()
    msg.utime = int(utime)
    msg.control_mode_expected = CONTROL_MODE_VELOCITY
    msg.num_joint_velocity = len(velocity)
    msg.joint_velocity = [float(x) for x in velocity]
    return msg


def TorqueCommand(utime: int, torque) -> lcmt_panda_command:
    """A torque command (module docstring)."""
    msg = lcmt_panda_command()
    msg.utime = int(utime)
    msg.control_mode_expected = CONTROL_MODE_TORQUE
    msg.num_joint_torque = len(torque)
    msg.joint_torque = [float(x) for x in torque]
    return msg


def StatusMessage(utime: int, q, v, tau=None) -> lcmt_panda_status:
    """A status with q, v (and the measured torque ``tau``), the rest zero."""
    n = len(q)
    msg = lcmt_panda_status()
    msg.utime = int(utime)
    msg.robot_utime = int(utime)
    msg.num_joints = n
    zeros = [0.0] * n
    msg.joint_position = [float(x) for x in q]
    msg.joint_velocity = [float(x) for x in v]
    msg.joint_position_desired = zeros
    msg.joint_velocity_desired = zeros
    msg.joint_acceleration_desired = zeros
    msg.joint_torque = zeros if tau is None else [float(x) for x in tau]
    msg.joint_torque_desired = zeros
    msg.joint_torque_external = zeros
    msg.control_command_success_rate = 1.0
    msg.robot_mode = lcmt_panda_status.kMove
    msg.control_mode = CONTROL_MODE_TORQUE
    return msg
