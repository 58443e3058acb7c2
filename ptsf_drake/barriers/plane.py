"""The plane barrier of paper eq. 57."""

import numpy as np

from ptsf_drake.barriers.base import Barrier, ShapeRows, row_dots, row_products
from ptsf_drake.checks import as_finite, as_nonnegative, as_vector3
from ptsf_drake.errors import ConfigurationError


class PlaneRows(ShapeRows):
    """Eq. 57 on many points: ``dh/dp = n'``, ``H = 0``."""

    def __init__(self, shapes):
        super().__init__(shapes)
        self.normal = np.array([s.normal for s in self.shapes]).reshape(-1, 3)
        self.offset = np.array([s.offset_m for s in self.shapes])

    def evaluate(self, p, K, b):
        row = row_products(self.normal, K)  # n' [J, Jdot v, J v]
        b[:] = row[:, :-2]  # eq. 24
        h = row_dots(self.normal, p) - self.offset
        return h, row[:, -1].copy(), row[:, -2].copy()

    def values(self, p, K, b):
        return row_dots(self.normal, p) - self.offset


class PlaneBarrier(Barrier):
    r"""Keeps a point on the positive side of a plane (paper eq. 57).

    .. math:: h(p) = n^T p - d, \quad \|n\| = 1.

    The paper's table is ``normal=(0, 0, 1)``, ``offset_m=z_table``.
    Parameters (:meth:`~Barrier.parameters`): ``normal`` (3, unit),
    ``offset_m``.
    """

    parameter_fields = (("normal", (3,)), ("offset_m", (1,)))
    inflated_field = "offset_m"
    block_type = PlaneRows
    h_unit = "m"

    def __init__(self, *, normal=(0.0, 0.0, 1.0), offset_m: float, name="plane"):
        n = as_vector3(normal, "normal")
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            raise ConfigurationError(f"normal={normal!r} must be non-zero")
        self.normal = n / norm
        self.offset_m = as_finite(offset_m, "offset_m")
        self.name = name
        self._hessian = np.zeros((3, 3))

    def value(self, p):
        return float(self.normal @ p - self.offset_m)

    def gradient(self, p):
        return self.normal

    def hessian(self, p):
        return self._hessian

    def distance(self, p):
        """Signed distance to the plane (moved, if it was grown)."""
        return self.value(p)

    def fill_row(self, b, p, K):
        """The row in closed form (eq. 57): ``dh/dp = n'``, ``H = 0``."""
        row = self.normal @ K  # n' [J, Jdot v, J v]
        b[:] = row[:-2]  # eq. 24
        h = float(self.normal @ p) - self.offset_m
        return h, float(row[-1]), float(row[-2])

    def inflated(self, radius_m):
        """The plane moved ``radius_m`` along its normal (its ``distance``
        then is to the moved plane, as for every shape)."""
        r = as_nonnegative(radius_m, "radius_m")
        return self._grown(
            PlaneBarrier(
                normal=self.normal, offset_m=self.offset_m + r, name=self.name
            ),
            r,
        )

    def __repr__(self):
        return f"PlaneBarrier(normal={self.normal.tolist()}, offset_m={self.offset_m})"
