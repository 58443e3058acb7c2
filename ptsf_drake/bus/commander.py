"""A scripted commander: joint waypoints, tracked by a PD in torque.

:class:`WaypointCommander` reads the status and returns the nominal torque
command, gravity-free as a Panda's driver wants it (the FCI adds gravity):
``tau = K_p (q_d(t) - q) + K_d (qdot_d(t) - v)`` along straight joint
segments between the waypoints, each timed by a smooth (quintic) blend; t is
the status's utime since the first status. It knows nothing of obstacles:
the guard is what keeps it safe. With ``mode="velocity"`` it sends velocity
commands instead, ``v = qdot_d + 5 (q_d - q)``.

Over a bus the command reaches the arm late (between processes here: 6-10 ms
median, up to the driver's 50 ms expiry; docs/hardware.md), so the loop's
delay margin must exceed that age. A diagonal PD's is set by its fastest
mode: the damping rate ``a = max eig(M^-1 K_d)``, stable under a pure delay
``tau`` only while ``a tau < pi/2``. :data:`PANDA_KP`/:data:`PANDA_KD` give
``a`` = 1285 1/s on the Panda's sweep (the light j1-j3 and wrist modes): a
margin of 1.2 ms, lost at 2 periods of delay. With ``plant`` the commander
shapes its gains by the mass matrix instead (``inertia`` gains):
``tau = M(q) (qddot_d + wn^2 (q_d - q) + 2 zeta wn (qdot_d - v))``, every
mode at ``wn`` and damping rate ``2 zeta wn`` (20 1/s by default: a margin
of ``pi / (2 * 2 zeta wn)`` = 78 ms, beyond the 50 ms expiry).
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


#: The ``inertia`` gains (1/s): every mode at wn, damped at 2 zeta wn.
INERTIA_WN = 10.0
INERTIA_ZETA = 1.0


def _blend(s: float) -> tuple[float, float, float]:
    """The quintic 10 s^3 - 15 s^4 + 6 s^5 on [0, 1], its first and second
    derivatives."""
    s = min(max(s, 0.0), 1.0)
    return (
        s**3 * (10 - 15 * s + 6 * s * s),
        30 * s * s * (1 - s) ** 2,
        60 * s * (1 - s) * (1 - 2 * s),
    )


def DampingRate(plant, kd, qs) -> float:
    """The fastest damping mode of the diagonal gains ``kd`` on ``plant``
    along the positions ``qs``: ``max eig(M(q)^-1 diag(kd))`` (1/s); a pure
    delay ``tau`` keeps the damping stable only while ``rate * tau < pi/2``."""
    context = plant.CreateDefaultContext()
    kd = np.asarray(kd, dtype=float)
    rate = 0.0
    for q in np.atleast_2d(qs):
        plant.SetPositions(context, q)
        M = plant.CalcMassMatrix(context)
        rate = max(
            rate, float(np.linalg.eigvals(np.linalg.solve(M, np.diag(kd))).real.max())
        )
    return rate


class WaypointCommander:
    """The commander (module docstring).

    Args:
        waypoints: joint positions, the first the start.
        durations_s: the time of each segment (one fewer than waypoints).
        kp, kd: the joint gains.
        plant: the robot's model: the ``inertia`` gains (module docstring)
            instead of ``kp``, ``kd``.
        wn, zeta: the ``inertia`` gains.
    """

    def __init__(
        self,
        waypoints,
        durations_s,
        *,
        kp=PANDA_KP,
        kd=PANDA_KD,
        mode="torque",
        plant=None,
        wn=INERTIA_WN,
        zeta=INERTIA_ZETA,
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
        if plant is not None and not (wn > 0 and zeta > 0):
            raise ConfigurationError(f"wn={wn!r} and zeta={zeta!r} must be > 0")
        self.plant = plant
        self.wn, self.zeta = float(wn), float(zeta)
        self._context = None if plant is None else plant.CreateDefaultContext()
        self._utime0 = None
        self.malformed = 0

    def Desired(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(q_d, qdot_d) at t."""
        return self._Desired(t)[:2]

    def _Desired(self, t: float):
        for k, T in enumerate(self.durations):
            if t < T:
                a, b = self.waypoints[k], self.waypoints[k + 1]
                s, ds, dds = _blend(t / T)
                return a + s * (b - a), ds / T * (b - a), dds / T**2 * (b - a)
            t -= T
        return self.waypoints[-1].copy(), np.zeros(self.n), np.zeros(self.n)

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
        qd, vd, ad = self._Desired((status.utime - self._utime0) * 1e-6)
        if self.mode == "velocity":
            v = vd + VELOCITY_GAIN * (qd - status.q)
            return VelocityCommand(status.utime, v)
        if self.plant is not None:
            self.plant.SetPositions(self._context, status.q)
            M = self.plant.CalcMassMatrix(self._context)
            wn, zeta = self.wn, self.zeta
            accel = ad + wn * wn * (qd - status.q) + 2 * zeta * wn * (vd - status.v)
            return TorqueCommand(status.utime, M @ accel)
        tau = self.kp * (qd - status.q) + self.kd * (vd - status.v)
        return TorqueCommand(status.utime, tau)
