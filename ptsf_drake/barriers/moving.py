r"""Moving obstacles: a shape carried along a path that is known only at run time.

A :class:`MovingBarrier` is a shape ``h_O`` given in the obstacle's own frame
O, whose origin follows a point c(t) of the world (a translation, no
rotation): ``h(p, t) = h_O(p - c(t))``. With ``r = p - c`` the row of a
control point is the static one (eqs. 22-24) of the relative motion,

.. math:: \dot h = \nabla h_O\,(J v - \dot c), \qquad
          \ddot h = b^T \nu + (J v - \dot c)^T H (J v - \dot c)
                    + \nabla h_O\,(\dot J v - \ddot c),

``b^T = \nabla h_O J``: the shape's :meth:`~Barrier.fill_row` at ``p - c``
with ``K = [J, Jdot v - cddot, J v - cdot]``. For the sphere,
``h = |p - c|^2 - R^2``, ``hdot = 2 (p - c)'(J v - cdot)`` and ``hddot = 2 |J v
- cdot|^2 + 2 (p - c)'(J nu + Jdot v - cddot)``.

The filter reads ``(c, cdot, cddot)`` (9 numbers, world frame, metres and
seconds) every tick from its input port ``"<name>_motion"``
(:attr:`MovingBarrier.motion_port`): a ``TrajectorySource(trajectory,
output_derivative_order=2)`` of a 3-d trajectory gives exactly that, and so
can a perception system's estimate. The row's guarantee holds for the motion
the port reports; a motion the port does not know (an estimate's error) is
not covered.
"""

import copy

import numpy as np

from ptsf_drake.barriers.base import Barrier
from ptsf_drake.barriers.sphere import SphereBarrier
from ptsf_drake.checks import as_nonnegative
from ptsf_drake.errors import ConfigurationError

MOTION_SIZE = 9
"""The size of a motion input: the centre c, its velocity and acceleration."""


class MovingBarrier(Barrier):
    """A shape in its own frame, translated by a point c(t) read at run time.

    Args:
        shape: the obstacle in its frame O (e.g. a ``SphereBarrier`` centred at
            the origin); its parameters are this obstacle's parameters.
        name: the obstacle's name (default: the shape's); the filter's input
            port is ``"<name>_motion"``.

    :meth:`value`, :meth:`gradient`, :meth:`hessian` and :meth:`distance`
    are the shape's at a point given *relative to c* (``p - c``).
    """

    def __init__(self, *, shape: Barrier, name: str | None = None):
        if not isinstance(shape, Barrier) or isinstance(shape, MovingBarrier):
            raise ConfigurationError(
                f"shape={shape!r} must be a (static) Barrier, in the obstacle's frame"
            )
        self.shape = shape
        self.name = shape.name if name is None else str(name)

    @property
    def motion_port(self) -> str:
        """The name of the filter's input port that carries ``(c, cdot, cddot)``."""
        return f"{self.name}_motion"

    @property
    def inflation_m(self) -> float:
        return self.shape.inflation_m

    @property
    def h_unit(self) -> str | None:
        return self.shape.h_unit

    def value(self, p):
        return self.shape.value(p)

    def gradient(self, p):
        return self.shape.gradient(p)

    def hessian(self, p):
        return self.shape.hessian(p)

    def distance(self, p):
        return self.shape.distance(p)

    def fill_row(self, b, p, K):
        """The shape's row at a relative point ``p - c`` and relative ``K``."""
        return self.shape.fill_row(b, p, K)

    def inflated(self, radius_m):
        """The same moving obstacle with its shape grown by ``radius_m``."""
        out = copy.copy(self)
        out.shape = self.shape.inflated(as_nonnegative(radius_m, "radius_m"))
        return out

    # The obstacle's parameters are its shape's.

    def parameter_layout(self):
        return self.shape.parameter_layout()

    def parameters(self):
        return self.shape.parameters()

    def geometry(self, vector=None):
        return self.shape.geometry(vector)

    def with_parameters(self, vector):
        out = copy.copy(self)
        out.shape = self.shape.with_parameters(vector)
        return out

    def __repr__(self):
        return f"MovingBarrier(shape={self.shape!r}, name={self.name!r})"


class MovingSphereBarrier(MovingBarrier):
    """A ball of radius ``radius_m`` whose centre c(t) comes from the filter's
    input port ``"<name>_motion"`` (paper eq. 56 with a moving centre).

    Parameter (:meth:`~Barrier.parameters`): ``radius_m``.
    """

    parameter_fields = (("radius_m", (1,)),)
    inflated_field = "radius_m"

    def __init__(self, *, radius_m: float, name: str = "moving_sphere"):
        super().__init__(
            shape=SphereBarrier(center_m=np.zeros(3), radius_m=radius_m, name=name),
            name=name,
        )

    @property
    def radius_m(self) -> float:
        return self.shape.radius_m

    parameter_layout = Barrier.parameter_layout
    geometry = Barrier.geometry
    with_parameters = Barrier.with_parameters

    def parameters(self):
        return self.shape.parameters()[3:]  # the ball's radius as declared

    def _settings(self):
        return {"name": self.name}

    def __repr__(self):
        return f"MovingSphereBarrier(radius_m={self.radius_m}, name={self.name!r})"
