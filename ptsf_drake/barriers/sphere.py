"""The sphere barrier of paper eq. 56."""

import numpy as np

from ptsf_drake.barriers.base import Barrier, ShapeRows, row_dots, row_products
from ptsf_drake.checks import as_finite, as_nonnegative, as_vector3
from ptsf_drake.errors import ConfigurationError


class SphereRows(ShapeRows):
    """Eq. 56 on many points: ``dh/dp = 2 (p - c)'``, ``H = 2 I``."""

    def __init__(self, shapes):
        super().__init__(shapes)
        self.center = np.array([s.center_m for s in self.shapes]).reshape(-1, 3)
        self.radius2 = np.array([s.radius_m**2 for s in self.shapes])

    def evaluate(self, p, K, b):
        d = p - self.center
        row = row_products(d, K)  # (p - c)' [J, Jdot v, J v]
        np.multiply(row[:, :-2], 2.0, out=b)  # eq. 24
        jv = K[:, :, -1]
        h = row_dots(d, d) - self.radius2
        return h, 2.0 * row[:, -1], 2.0 * row[:, -2] + 2.0 * row_dots(jv, jv)

    def values(self, p, K, b):
        d = p - self.center
        return row_dots(d, d) - self.radius2


class SphereBarrier(Barrier):
    r"""Keeps a point outside a ball (paper eq. 56).

    .. math:: h(p) = \|p - c\|^2 - R^2, \quad \nabla h = 2 (p - c)^T,
              \quad \nabla^2 h = 2 I.

    Parameters (:meth:`~Barrier.parameters`): ``center_m`` (3), ``radius_m``.
    """

    parameter_fields = (("center_m", (3,)), ("radius_m", (1,)))
    inflated_field = "radius_m"
    block_type = SphereRows
    h_unit = "m^2"

    def __init__(self, *, center_m, radius_m: float, name: str = "sphere"):
        self.center_m = as_vector3(center_m, "center_m")
        self.radius_m = as_finite(radius_m, "radius_m")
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
        """Exact signed distance to the ball (grown, if it was)."""
        return float(np.linalg.norm(p - self.center_m) - self.radius_m)

    def fill_row(self, b, p, K):
        """The row in closed form (eq. 56): ``dh/dp = 2 (p - c)'``, ``H = 2 I``."""
        d = p - self.center_m
        row = d @ K  # (p - c)' [J, Jdot v, J v]
        np.multiply(row[:-2], 2.0, out=b)  # eq. 24
        jv = K[:, -1]
        h = float(d @ d) - self.radius_m**2
        return h, 2.0 * float(row[-1]), 2.0 * float(row[-2]) + 2.0 * float(jv @ jv)

    def inflated(self, radius_m):
        """The ball with its radius grown by ``radius_m`` (its ``distance``
        then is to the grown surface, as for every shape)."""
        r = as_nonnegative(radius_m, "radius_m")
        return self._grown(
            SphereBarrier(
                center_m=self.center_m, radius_m=self.radius_m + r, name=self.name
            ),
            r,
        )

    def __repr__(self):
        return (
            f"SphereBarrier(center_m={self.center_m.tolist()}, "
            f"radius_m={self.radius_m})"
        )
