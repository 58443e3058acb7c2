"""A scripted commander: joint waypoints, tracked by a PD in torque.

:class:`WaypointCommander` reads the status and returns the nominal torque
command, gravity-free as a Panda's driver wants it (the FCI adds gravity):
``tau = K_p (q_d(t) - q) + K_d (qdot_d(t) - v)`` along straight joint
segments between the waypoints, each timed by a smooth (quintic) blend; t is
the status's utime since the first status. It knows nothing of obstacles:
the guard is what keeps it safe. With ``mode="velocity"`` it sends velocity
commands instead, ``v = qdot_d + 5 (q_d - q)``.
"""

import numpy as np

from ptsf_drake.bus.messages import (
    DecodeStatus,
    MalformedMessageError,
    TorqueCommand,
    VelocityCommand,
)
from ptsf_drake.errors import ConfigurationError

#: The Panda's sweep of joint 1 (tests/test_scene.py's start and goal).
PANDA_Q_START = np.array([-1.2, 0.2, 0.0, -1.9, 0.0, 2.1, 0.8])
PANDA_Q_GOAL = np.array([1.2, 0.2, 0.0, -1.9, 0.0, 2.1, 0.8])

#: Joint gains for the Panda (N m/rad, N m s/rad): stiff on the heavy joints,
#: soft on the wrist (whose links are light: a 1-2 ms delay would make stiff
#: wrist gains unstable).
PANDA_KP = np.array([300.0, 300.0, 300.0, 300.0, 50.0, 30.0, 10.0])
PANDA_KD = np.array([30.0, 30.0, 30.0, 30.0, 5.0, 3.0, 1.5])


#: The velocity-mode commander's position gain (1/s): ``v = qdot_d + 5 (q_d - q)``.
VELOCITY_GAIN = 5.0


def _blend(s: float) -> tuple[float, float]:
    """The quintic 10 s^3 - 15 s^4 + 6 s^5 on [0, 1] and its derivative."""
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2


class WaypointCommander:
    """The commander (module docstring).

    Args:
        waypoints: joint positions, the first the start.
        durations_s: the time of each segment (one fewer than waypoints).
        kp, kd: the joint gains.
    """

    def __init__(
        self, waypoints, durations_s, *, kp=PANDA_KP, kd=PANDA_KD, mode="torque"
    ):
        self.waypoints = np.asarray(waypoints, dtype=float)
        self.durations = np.asarray(durations_s, dtype=float).reshape(-1)
        if self.waypoints.ndim != 2 or len(self.waypoints) < 2:
            raise ConfigurationError("waypoints must be 2 or more joint vectors")
        if len(self.durations) != len(self.waypoints) - 1 or np.any(
            ~(self.durations > 0)
        ):
            raise ConfigurationError(
                f"durations_s={self.durations.tolist()} must be "
                f"{len(self.waypoints) - 1} times > 0"
            )
        if mode not in ("torque", "velocity"):
            raise ConfigurationError(f"mode={mode!r} must be 'torque' or 'velocity'")
        self.mode = mode
        self.n = self.waypoints.shape[1]
        self.kp = np.asarray(kp, dtype=float)
        self.kd = np.asarray(kd, dtype=float)
        self._utime0 = None
        self.malformed = 0

    def Desired(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(q_d, qdot_d) at t."""
        for k, T in enumerate(self.durations):
            if t < T:
                a, b = self.waypoints[k], self.waypoints[k + 1]
                s, ds = _blend(t / T)
                return a + s * (b - a), ds / T * (b - a)
            t -= T
        return self.waypoints[-1].copy(), np.zeros(self.n)

    def OnStatus(self, data: bytes):
        """The nominal command for a status message (its bytes), or None if
        the status is malformed."""
        try:
            status = DecodeStatus(data, self.n)
        except MalformedMessageError:
            self.malformed += 1
            return None
        if self._utime0 is None:
            self._utime0 = status.utime
        qd, vd = self.Desired((status.utime - self._utime0) * 1e-6)
        if self.mode == "velocity":
            v = vd + VELOCITY_GAIN * (qd - status.q)
            return VelocityCommand(status.utime, v)
        tau = self.kp * (qd - status.q) + self.kd * (vd - status.v)
        return TorqueCommand(status.utime, tau)
