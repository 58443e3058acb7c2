"""Joint Coulomb friction as a system (Drake's URDF parser ignores it).

Per joint j, a smoothed Coulomb friction against the joint's velocity::

    tau_f,j = -F_c,j tanh(v_j / v_s,j),

F_c in N m (N for a prismatic joint), v_s the velocity scale in rad/s (m/s)
below which the friction fades out linearly (slope ``F_c / v_s``); for
``|v| >= 3 v_s`` it is within 0.5 % of ``-F_c sign(v)``. Connect its output to
the plant's ``applied_generalized_force`` input: then it is unmodelled friction
that no controller model contains.

On a discrete ``MultibodyPlant`` of step h this input is sampled at the start
of each step (explicit), while the joint damping D is implicit. Near v = 0 a
joint j alone (effective inertia ``m_j = 1 / (M^-1)_jj``) then steps as
``v+ = (m_j - h F_c,j / v_s,j) / (m_j + h D_j) v``: the friction reverses the
joint's velocity at every step unless ``v_s,j >= h F_c,j / m_j``, and the joint
chatters (at about ``+-h F_c,j / (2 m_j + h D_j)``) unless ``v_s,j > h F_c,j /
(2 m_j + h D_j)``. :func:`velocity_scale_floor` gives the first bound; on
Baxter at 1 ms and 0.5 N m it is 0.003 rad/s for joints 1-4, 0.03 rad/s for
w0 and w1 and 0.9 rad/s for w2 (m = 5.5e-4 kg m^2), at the study's start configuration.
"""

import math
from collections.abc import Sequence

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, LeafSystem

from ptsf_drake.errors import ConfigurationError


def _per_joint(value, n: int, name: str, *, positive: bool) -> np.ndarray:
    try:
        x = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{name}={value!r} must be a number or {n}") from None
    if x.ndim == 0:
        x = np.full(n, float(x))
    bound = "> 0" if positive else ">= 0"
    if x.shape != (n,):
        raise ConfigurationError(
            f"{name}={value!r} must be one number or {n} (one per velocity)"
        )
    if not (np.all(np.isfinite(x)) and np.all(x > 0 if positive else x >= 0)):
        raise ConfigurationError(f"{name}={value!r} must be finite and {bound}")
    return x


class JointFriction(LeafSystem):
    """Smoothed Coulomb friction ``-F_c tanh(v / v_s)`` on every velocity.

    .. pydrake_system::

        name: JointFriction
        input_ports:
        - state
        output_ports:
        - friction_torque

    ``state`` is ``[q; v]``; ``friction_torque`` (one generalized force per
    velocity) depends on v only (direct feedthrough).

    Args:
        num_positions: size of q.
        num_velocities: size of v.
        friction_nm: F_c (>= 0), one for all joints or one per velocity.
        velocity_scale_rad_s: v_s (> 0), one or one per velocity. On a
            discrete plant see :func:`velocity_scale_floor`.
    """

    def __init__(
        self,
        *,
        num_positions: int,
        num_velocities: int,
        friction_nm: float | Sequence[float],
        velocity_scale_rad_s: float | Sequence[float] = 0.01,
    ):
        super().__init__()
        for name, value in (
            ("num_positions", num_positions),
            ("num_velocities", num_velocities),
        ):
            if not (isinstance(value, int) and value >= 0):
                raise ConfigurationError(f"{name}={value!r} must be an integer >= 0")
        n = num_velocities
        self.friction_nm = _per_joint(friction_nm, n, "friction_nm", positive=False)
        self.velocity_scale_rad_s = _per_joint(
            velocity_scale_rad_s, n, "velocity_scale_rad_s", positive=True
        )
        self._nq = num_positions
        self._state_port = self.DeclareVectorInputPort(
            "state", num_positions + num_velocities
        )
        self._friction_port = self.DeclareVectorOutputPort(
            "friction_torque",
            n,
            self._CalcFriction,
            {self._state_port.ticket()},
        )

    def get_state_input_port(self):
        return self._state_port

    def get_friction_torque_output_port(self):
        return self._friction_port

    def CalcFriction(self, v: np.ndarray) -> np.ndarray:
        """``-F_c tanh(v / v_s)`` for the velocities v."""
        return -self.friction_nm * np.tanh(np.asarray(v) / self.velocity_scale_rad_s)

    def _CalcFriction(self, context, output: BasicVector):
        v = self._state_port.Eval(context)[self._nq :]
        output.SetFromVector(self.CalcFriction(v))


def velocity_scale_floor(
    *,
    plant: MultibodyPlant,
    friction_nm: float | Sequence[float],
    time_step_s: float,
    q: np.ndarray | None = None,
) -> np.ndarray:
    """The smallest v_s per joint (rad/s) for which the explicitly sampled
    friction of a discrete plant does not reverse a joint's velocity in one
    step: ``h F_c,j / m_j`` with ``m_j = 1 / (M(q)^-1)_jj`` (module docstring).

    Args:
        plant: a finalized plant (its M at ``q``; default: its default q).
        friction_nm: F_c, one or one per velocity.
        time_step_s: the discrete plant's step h.
        q: the configuration (the effective inertias vary little with q).
    """
    if not (
        isinstance(time_step_s, int | float)
        and math.isfinite(time_step_s)
        and time_step_s > 0
    ):
        raise ConfigurationError(f"time_step_s={time_step_s!r} must be finite and > 0")
    n = plant.num_velocities()
    F_c = _per_joint(friction_nm, n, "friction_nm", positive=False)
    context = plant.CreateDefaultContext()
    if q is not None:
        plant.SetPositions(context, np.asarray(q, dtype=float))
    m = 1.0 / np.diag(np.linalg.inv(plant.CalcMassMatrix(context)))
    return time_step_s * F_c / m
