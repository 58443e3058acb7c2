r"""A position servo's tracking bound: how far the arm q trails its set point q_d.

The velocity filter's tracking margin (``docs/velocity.md``, "Safe where the
arm is") needs e_bar with ``|q_j(t) - q_d,j(t)| <= e_bar_j`` at all times.
:func:`pd_tracking_estimate` estimates it from a plant's PD gains
(``JointActuator.get_controller_gains``) for a set point that the filter's
command moves: q_d integrates v, a velocity held over each period, with
``|v_j| <= v_max,j`` and optionally ``|v_k - v_(k-1)| <= a_max,j dt``.

Per joint, with its servo decoupled (gravity compensated by a feedforward,
the mass matrix's off-diagonal terms and the Coriolis terms neglected), the
error e = q_d - q obeys (S5)

    m e'' + kd e' + kp e = m qdd_d,     e(0) = e'(0) = 0,

for every inertia m in ``[m_max / 100, m_max]``, m_max a bound on the joint's
``M_jj(q)`` over every q: ``sum_b lambda_max(I_b,cm) + m_b r_bj^2`` over the
bodies b the joint moves, r_bj the chain's bound on the distance from the
joint's origin to b's centre of mass, plus the actuator's reflected inertia.
With g the impulse response of ``1 / (s^2 + (kd/m) s + kp/m)`` (S6):

- the acceleration bound: qdd_d is a train of impulses ``Delta v_k`` of at
  most ``a_max dt``, so ``|e| <= a_max (int |g| + dt TV(|g|))``;
- the velocity bound: ``e = g' * v_d``, so ``|e| <= v_max int |g'|``;

and e_bar_j is the smaller, at the worst m. It is an estimate under these
assumptions (a model, not a measurement): check it against a run's
``tracking_error_ratio`` diagnostic, and widen it when the arm carries a
load or touches something.
"""

import math
from collections.abc import Sequence

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex

from ptsf_drake.barriers.curvature import point_chain
from ptsf_drake.errors import ConfigurationError


def joint_inertia_bound(plant: MultibodyPlant, joint_index) -> float:
    """m_max >= M_jj(q) for every q (kg m^2), j the revolute joint's velocity."""
    joint = plant.get_joint(joint_index)
    j = joint.velocity_start()
    total = 0.0
    for index in range(plant.num_bodies()):
        body = plant.get_body(BodyIndex(index))
        mass = body.default_mass()
        if not mass > 0:
            continue
        com = body.default_com()
        chain = point_chain(plant, body, com)
        if j not in chain.velocities:
            continue
        r = chain.lengths_m[chain.velocities.index(j)]
        M_BBo = body.default_spatial_inertia()
        I_cm = M_BBo.Shift(com).CalcRotationalInertia().CopyToFullMatrix3()
        total += float(np.linalg.eigvalsh(I_cm)[-1]) + mass * r * r
    for index in plant.GetJointActuatorIndices():
        actuator = plant.get_joint_actuator(index)
        if actuator.joint().index() == joint.index():
            total += actuator.default_reflected_inertia()
    return total


def _response(m: float, kp: float, kd: float) -> tuple[float, float, float]:
    """(int |g|, TV(|g|), int |g'|) of S6 for inertia m: g(t) = (e^(s1 t) -
    e^(s2 t)) / (s1 - s2), s1, s2 the roots of m s^2 + kd s + kp, on a grid
    of 20000 steps over 40 time constants."""
    if not (kp > 0 and kd > 0 and m > 0):
        return math.inf, math.inf, math.inf
    disc = complex(kd * kd - 4.0 * m * kp)
    if abs(disc) < 1e-9 * kd * kd:  # critically damped: split the double root
        disc = complex(1e-9 * kd * kd)
    s1 = (-kd + np.sqrt(disc)) / (2.0 * m)
    s2 = (-kd - np.sqrt(disc)) / (2.0 * m)
    rate = min(-s1.real, -s2.real)
    t = np.linspace(0.0, 40.0 / rate, 20001)
    e1, e2 = np.exp(s1 * t), np.exp(s2 * t)
    g = np.abs(((e1 - e2) / (s1 - s2)).real)
    dg = np.abs(((s1 * e1 - s2 * e2) / (s1 - s2)).real)
    h = t[1] - t[0]
    return (
        float(np.trapezoid(g, dx=h)),
        float(np.abs(np.diff(g)).sum()),
        float(np.trapezoid(dg, dx=h)),
    )


def pd_tracking_estimate(
    plant: MultibodyPlant,
    *,
    period_s: float,
    velocity_limits: tuple[Sequence[float], Sequence[float]] | None = None,
    acceleration_limit: float | Sequence[float] | None = None,
) -> np.ndarray:
    """e_bar per joint (rad) of the plant's PD servo (module docstring, S5-S6).

    Args:
        plant: the plant with PD gains on its joint actuators (finalized).
        period_s: the filter's period dt (the command is held over it).
        velocity_limits: ``(lower, upper)`` of the command (default the
            plant's).
        acceleration_limit: the filter's a_max per joint (rad/s^2), or None.

    Raises:
        ConfigurationError: a joint with no PD-controlled actuator, or with
            neither bound finite.
    """
    n = plant.num_velocities()
    gains = {}
    for index in plant.GetJointActuatorIndices():
        actuator = plant.get_joint_actuator(index)
        if actuator.has_controller():
            g = actuator.get_controller_gains()
            gains[actuator.joint().velocity_start()] = (actuator, g.p, g.d)
    missing = [j for j in range(n) if j not in gains]
    if missing:
        raise ConfigurationError(
            f"the plant's velocities {missing} have no PD-controlled actuator "
            "(JointActuator.set_controller_gains): no servo to bound; give "
            "tracking_error_rad yourself"
        )
    if velocity_limits is None:
        lo, hi = plant.GetVelocityLowerLimits(), plant.GetVelocityUpperLimits()
    else:
        lo, hi = (np.asarray(x, dtype=float) for x in velocity_limits)
    v_max = np.maximum(np.abs(lo), np.abs(hi))
    a_max = (
        np.full(n, np.inf)
        if acceleration_limit is None
        else np.broadcast_to(np.asarray(acceleration_limit, dtype=float), (n,))
    )
    out = np.empty(n)
    for j in range(n):
        actuator, kp, kd = gains[j]
        m_max = joint_inertia_bound(plant, actuator.joint().index())
        worst_a = worst_v = 0.0
        for m in np.geomspace(m_max / 100, m_max, 12):
            integral, variation, integral_dg = _response(m, kp, kd)
            worst_a = max(worst_a, integral + period_s * variation)
            worst_v = max(worst_v, integral_dg)
        out[j] = min(a_max[j] * worst_a, v_max[j] * worst_v)
        if not np.isfinite(out[j]):
            raise ConfigurationError(
                f"joint {actuator.joint().name()!r}: no finite tracking bound "
                f"(kp={kp}, kd={kd}, v_max={v_max[j]}, a_max={a_max[j]}): give "
                "finite velocity limits or an acceleration_limit, or "
                "tracking_error_rad yourself"
            )
    return out


def calibrate_tracking_error(
    positions, set_points, *, factor: float = 1.5, floor_rad: float = 1e-4
) -> np.ndarray:
    """e_bar from a calibration run: ``max(factor * max_t |q_j - q_d,j|,
    floor_rad)`` per joint, from the logged measured positions and set points
    (T x n each, the same samples). A measurement, not a bound: run the filter
    and ``tracking_margin`` that will be used, on representative paths, and
    check ``tracking_error_ratio`` <= 1 in later runs (``docs/velocity.md``,
    "Choosing e_bar")."""
    q = np.atleast_2d(np.asarray(positions, dtype=float))
    q_d = np.atleast_2d(np.asarray(set_points, dtype=float))
    if q.shape != q_d.shape or q.size == 0:
        raise ConfigurationError(
            f"positions {q.shape} and set_points {q_d.shape} must be the same "
            "non-empty T x n samples"
        )
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(q_d))):
        raise ConfigurationError("positions and set_points must be finite")
    if not (math.isfinite(factor) and factor >= 1.0):
        raise ConfigurationError(f"factor={factor!r} must be a finite number >= 1")
    if not (math.isfinite(floor_rad) and floor_rad > 0.0):
        raise ConfigurationError(f"floor_rad={floor_rad!r} must be > 0 (rad)")
    return np.maximum(factor * np.abs(q - q_d).max(axis=0), floor_rad)


__all__ = ["calibrate_tracking_error", "joint_inertia_bound", "pd_tracking_estimate"]
