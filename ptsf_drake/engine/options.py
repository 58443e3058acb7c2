"""The levels' options checked: each bad value raises ConfigurationError naming it."""

import math
from collections.abc import Mapping

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers import JointLimitBarrier
from ptsf_drake.barriers.curvature import CurvatureBoundError, row_curvature_bounds
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.schedules import GainSchedule


def check_margin(margin) -> float:
    if not (
        isinstance(margin, int | float)
        and not isinstance(margin, bool)
        and math.isfinite(margin)
        and margin >= 0
    ):
        raise ConfigurationError(
            f"margin_rad_s2={margin!r} must be a finite number >= 0"
        )
    return float(margin)


def check_damping_step(step, plant: MultibodyPlant) -> float:
    """``implicit_damping_step_s`` checked (None: the plant's time step)."""
    if step is None:
        return float(plant.time_step())
    if isinstance(step, bool) or not (
        isinstance(step, int | float) and math.isfinite(step) and step >= 0
    ):
        raise ConfigurationError(
            f"implicit_damping_step_s={step!r} must be a finite number >= 0 "
            "(the discrete plant's time step in s; 0 for a continuous plant)"
        )
    return float(step)


def check_torque_limits(limits, n_actuators: int):
    """``(lower, upper)`` as arrays, or (None, None) for no limits."""
    if limits is None:
        return None, None
    try:
        lower, upper = (np.array(x, dtype=float).reshape(-1) for x in limits)
    except (TypeError, ValueError):
        raise ConfigurationError(
            f"torque_limits={limits!r} must be (lower, upper), each "
            f"{n_actuators} numbers"
        ) from None
    if lower.shape != (n_actuators,) or upper.shape != (n_actuators,):
        raise ConfigurationError(
            f"torque_limits={limits!r} must be (lower, upper), each "
            f"{n_actuators} numbers (one per actuator)"
        )
    if np.any(np.isnan(lower)) or np.any(np.isnan(upper)) or np.any(lower >= upper):
        raise ConfigurationError(
            f"torque_limits={limits!r}: each lower limit must be below its "
            "upper limit (+-inf allowed, NaN not)"
        )
    return lower, upper


def check_period(period_s, schedule: GainSchedule) -> float:
    """A held command's period: > 0, with ``alpha_max dt <= 1``
    (``docs/velocity.md``)."""
    if not (
        isinstance(period_s, int | float)
        and not isinstance(period_s, bool)
        and math.isfinite(period_s)
        and period_s > 0
    ):
        raise ConfigurationError(f"period_s={period_s!r} must be a number > 0")
    dt = float(period_s)
    alpha_max = schedule.first_order_gain_max
    if alpha_max * dt > 1.0:
        hint = (
            f"; use mu2_max <= 1 / (c dt) = {1.0 / (schedule.c * dt):g}"
            if hasattr(schedule, "mu2_max")
            else ""
        )
        raise ConfigurationError(
            f"alpha_max * period_s = {alpha_max:g} * {dt:g} = {alpha_max * dt:g} "
            f"> 1 for {schedule!r}: a command held for a period must have "
            f"alpha dt <= 1{hint}"
        )
    return dt


def check_velocity_limits(limits, plant: MultibodyPlant, n: int):
    if limits is None:
        lo = np.array(plant.GetVelocityLowerLimits(), dtype=float)
        hi = np.array(plant.GetVelocityUpperLimits(), dtype=float)
        what = "the plant's velocity limits"
    else:
        try:
            arr = [np.array(x, dtype=float).reshape(-1) for x in limits]
        except (TypeError, ValueError):
            arr = None
        if arr is None or len(arr) != 2 or any(a.shape != (n,) for a in arr):
            raise ConfigurationError(
                f"velocity_limits={limits!r} must be (lower, upper), each {n} numbers"
            )
        lo, hi = arr
        what = f"velocity_limits={limits!r}"
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > 0) or np.any(hi < 0):
        raise ConfigurationError(
            f"{what}: each lower limit must be <= 0 and each upper limit >= 0 "
            f"(v = 0 is the filter's fallback); lower={lo.tolist()}, "
            f"upper={hi.tolist()}"
        )
    return lo, hi


def check_per_joint(value, name: str, n: int):
    """None, or n finite numbers > 0 (one broadcast to all)."""
    if value is None:
        return None
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    except (TypeError, ValueError):
        arr = None
    if arr is None or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ConfigurationError(
            f"{name}={value!r} must be one finite number > 0, or {n} of them"
        )
    return arr


def curvature_bounds_of(
    plant: MultibodyPlant,
    barriers,
    curvature_bound=None,
    *,
    obstacle_region_m=None,
    kinks: str = "raise",
) -> np.ndarray:
    """One lambda per row from the velocity filter's ``curvature_bound``.

    None (the default): computed for every row,
    :func:`~ptsf_drake.barriers.curvature.row_curvature_bounds` with
    ``obstacle_region_m`` and ``kinks``; a mapping ``{label or row index:
    lambda}``: those rows' given, the others computed; one number for every
    row, or one per row: the caller's (0 for a joint-limit row, linear in q).
    A bound of 0 means no guarantee between samples.

    Raises:
        CurvatureBoundError: a row whose bound cannot be computed; the message
            names the row and the filter's options that resolve it.
        ConfigurationError: any other bad value, named.
    """
    m = len(barriers)
    if curvature_bound is None or isinstance(curvature_bound, Mapping):
        try:
            return row_curvature_bounds(
                plant,
                barriers,
                given=curvature_bound,
                obstacle_region_m=obstacle_region_m,
                kinks=kinks,
            )
        except CurvatureBoundError as e:
            raise e.At(e.row, e.label, give=_GIVE) from None
    lam = None
    if not isinstance(curvature_bound, bool | str):
        try:
            lam = np.array(curvature_bound, dtype=float)
        except (TypeError, ValueError):
            lam = None
    if lam is not None and lam.ndim == 0:
        lam = np.full(m, float(lam))
    if (
        lam is None
        or lam.shape != (m,)
        or not np.all(np.isfinite(lam))
        or np.any(lam < 0)
    ):
        raise ConfigurationError(
            f"curvature_bound={curvature_bound!r} must be None (computed for "
            f"every row), one finite number >= 0, one per barrier ({m}), or "
            "{label or row index: lambda} (those rows given, the others computed)"
        )
    linear = np.array([isinstance(b, JointLimitBarrier) for b in barriers], bool)
    return np.where(linear, 0.0, lam) if m else lam


_GIVE = (
    "curvature_bound={label: lambda} (that row's bound, the others computed; "
    "or one number per row)"
)
