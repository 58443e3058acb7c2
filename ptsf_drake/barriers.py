"""Convex barrier functions h(p) on a point p in R^3, with their derivatives.

The safe set is ``h(p) >= 0`` (paper eq. 5). The filter needs h, its gradient
``dh/dp`` and its Hessian ``d2h/dp2``, which must be positive semidefinite
(eq. 6 as corrected in the errata: the obstacle is convex).
"""

import math
from abc import ABC, abstractmethod

import numpy as np

from ptsf_drake.errors import ConfigurationError


def _as_vector3(value, name: str) -> np.ndarray:
    p = np.asarray(value, dtype=float).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigurationError(f"{name}={value!r} must be 3 finite numbers")
    return p


def _as_finite(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{name}={value!r} must be a number") from None
    if not math.isfinite(x):
        raise ConfigurationError(f"{name}={value!r} must be finite")
    return x


class Barrier(ABC):
    """A C2 function h(p) whose zero super-level set is safe."""

    name: str = "barrier"

    @abstractmethod
    def value(self, p: np.ndarray) -> float:
        """h(p)."""

    @abstractmethod
    def gradient(self, p: np.ndarray) -> np.ndarray:
        """dh/dp, shape (3,)."""

    @abstractmethod
    def hessian(self, p: np.ndarray) -> np.ndarray:
        """d2h/dp2, shape (3, 3), positive semidefinite."""

    @abstractmethod
    def distance(self, p: np.ndarray) -> float:
        """Signed Euclidean distance of p to the obstacle's surface, in metres."""


class SphereBarrier(Barrier):
    r"""Keeps a point outside a ball (paper eq. 56).

    .. math:: h(p) = \|p - c\|^2 - R^2, \quad \nabla h = 2 (p - c)^T,
              \quad \nabla^2 h = 2 I.
    """

    def __init__(self, *, center_m, radius_m: float, name: str = "sphere"):
        self.center_m = _as_vector3(center_m, "center_m")
        self.radius_m = _as_finite(radius_m, "radius_m")
        if self.radius_m <= 0:
            raise ConfigurationError(f"radius_m={radius_m!r} must be > 0")
        self.name = name
        self._hessian = 2.0 * np.eye(3)

    def value(self, p):
        d = p - self.center_m
        return float(d @ d - self.radius_m**2)

    def gradient(self, p):
        return 2.0 * (p - self.center_m)

    def hessian(self, p):
        return self._hessian

    def distance(self, p):
        return float(np.linalg.norm(p - self.center_m) - self.radius_m)

    def __repr__(self):
        return (
            f"SphereBarrier(center_m={self.center_m.tolist()}, "
            f"radius_m={self.radius_m})"
        )


class PlaneBarrier(Barrier):
    r"""Keeps a point on the positive side of a plane (paper eq. 57).

    .. math:: h(p) = n^T p - d, \quad \|n\| = 1.

    The paper's table is ``normal=(0, 0, 1)``, ``offset_m=z_table``.
    """

    def __init__(self, *, normal=(0.0, 0.0, 1.0), offset_m: float, name="plane"):
        n = _as_vector3(normal, "normal")
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            raise ConfigurationError(f"normal={normal!r} must be non-zero")
        self.normal = n / norm
        self.offset_m = _as_finite(offset_m, "offset_m")
        self.name = name
        self._hessian = np.zeros((3, 3))

    def value(self, p):
        return float(self.normal @ p - self.offset_m)

    def gradient(self, p):
        return self.normal

    def hessian(self, p):
        return self._hessian

    def distance(self, p):
        return self.value(p)

    def __repr__(self):
        return (
            f"PlaneBarrier(normal={self.normal.tolist()}, offset_m={self.offset_m})"
        )
