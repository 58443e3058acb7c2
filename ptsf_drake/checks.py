"""Checks of user-given parameters; each raises ConfigurationError naming the value."""

import math

import numpy as np

from ptsf_drake.errors import ConfigurationError


def as_vector3(value, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigurationError(f"{name}={value!r} must be 3 finite numbers")
    return p


def as_finite(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{name}={value!r} must be a number") from None
    if not math.isfinite(x):
        raise ConfigurationError(f"{name}={value!r} must be finite")
    return x


def as_rotation(value, name: str) -> np.ndarray:
    if hasattr(value, "matrix"):  # pydrake RotationMatrix
        value = value.matrix()
    # One memory order (C), so that products with R do not depend on how it
    # was given (Drake's matrices are column-major): equal R, equal rows.
    R = np.array(value, dtype=float, order="C")
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ConfigurationError(f"{name}={value!r} must be a 3x3 rotation matrix")
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-9 or np.linalg.det(R) < 0:
        raise ConfigurationError(
            f"{name} must be a proper rotation (R'R = I within 1e-9, det +1); "
            f"its R'R - I is {err:.3g} and det {np.linalg.det(R):.6g}"
        )
    return R


def as_nonnegative(value, name: str) -> float:
    x = as_finite(value, name)
    if x < 0:
        raise ConfigurationError(f"{name}={value!r} must be >= 0")
    return x
