r"""The barrier protocol: shapes h(p), and the QP row each barrier gives.

**Shapes.** A :class:`Barrier` is a C2 function h(p) of a point p in R^3 with
the safe set ``h(p) >= 0`` (paper eq. 5). It gives h, its gradient ``dh/dp``
and its Hessian ``H = d2h/dp2``, positive semidefinite (eq. 6 as corrected in
the errata: the obstacle is convex), and the signed distance to the obstacle.

**The row of a shape on a control point.** Along the motion of a control point
p(q) with Jacobian J (eq. 19) and ``Jdot v`` (eq. 20), h has the derivatives

.. math:: \dot h = \frac{\partial h}{\partial p} J v, \qquad
          \ddot h = b^T \nu + \ddot h_{drift}, \quad
          b^T = \frac{\partial h}{\partial p} J, \quad
          \ddot h_{drift} = v^T J^T H J v + \frac{\partial h}{\partial p} \dot J v

(eqs. 22, 24, 45). :meth:`Barrier.fill_row` computes them from the point's
motion matrix ``K = [J, Jdot v, J v]`` (3 x (n + 2), :func:`motion_matrix`):
one product ``dh/dp K`` gives ``b``, ``dh/dp Jdot v`` and ``hdot``. It writes
``b`` in place (into the filter's constraint matrix) and returns
``(h, hdot, hddot_drift)``, ``hddot_drift`` being ``hddot`` at ``nu = 0``. The
generic implementation uses :meth:`~Barrier.value`, :meth:`~Barrier.gradient`
and :meth:`~Barrier.hessian`: it is the reference row, and a subclass that
defines only those (and :meth:`~Barrier.distance`) works as is. A shape may
override it with a closed form (the sphere, eq. 56: H = 2 I; the plane,
eq. 57: H = 0) that must equal the generic row to round-off. A subclass that
redefines h (value, gradient or Hessian) without its own ``fill_row`` gets
the generic row back, so a parent's closed form never describes another h.

**The rows of the filter, in blocks.** The filter computes the rows of many
points at once (``barriers/blocks.py``). A shape's class names its family,
:attr:`Barrier.block_type`: a :class:`ShapeRows` subclass whose ``evaluate(p,
K, b)`` computes the rows of N points from the arrays ``p`` (N, 3) and ``K``
(N, 3, n + 2) with array operations, equal to :meth:`Barrier.fill_row` of each
row to round-off (``tests/test_blocks.py``). The default,
:class:`GenericShapeRows`, calls :meth:`fill_row` row by row: a shape that
defines only value, gradient and Hessian works, slower. The filter adds the
gains of its schedule, the same for every row, to all the rows at once::

    b' nu >= a,   a = -hddot_drift - k1 hdot - k0 h          (eq. 23, or 58)

**Adding a shape** (one file, ``barriers/<shape>.py``): the :class:`Barrier`
subclass with value, gradient, Hessian and distance, and optionally, for
speed, its ``ShapeRows`` subclass beside it, set as the class's
``block_type`` (``SphereRows`` in ``sphere.py`` is the pattern); add the
shape to ``tests/test_blocks.py``. A subclass that redefines h without its
own ``fill_row`` and ``block_type`` gets the generic ones back.

**Rows of another kind** (not a shape on one point, e.g. a pair of points).
An entry of ``SafetyFilter(barriers=...)`` that has a ``block_type`` (a
:class:`~ptsf_drake.barriers.blocks.RowBlock`) is computed by that block;
one that has only ``bind_row`` is bound once to the filter's model::

    fill_row = barrier.bind_row(plant, points)
    h, hdot, hddot_drift = fill_row(b, q, v, P, K)   # every tick

``bind_row`` appends the control points the row needs to ``points`` (once
each) and returns a function of the tick: the state ``(q, v)``, and per
control point ``points[k]`` its position ``P[k]`` and motion matrix ``K[k]``
(the generic :class:`~ptsf_drake.barriers.blocks.BoundRows`, row by row).

**Obstacle geometry as parameters.** A shape lists its obstacle's geometry in
:attr:`Barrier.parameter_fields` (constructor keyword and array shape, e.g.
the sphere's ``center_m`` (3) and ``radius_m`` (1)). :meth:`Barrier.parameters`
gives it as one vector, the obstacle as declared (before any growth by
:meth:`~Barrier.inflated`), and :meth:`Barrier.with_parameters` makes the
same kind of obstacle with another vector, grown as this one was (a shape's
``inflated`` returns ``self._grown(grown_shape, radius_m)``, which records
the growth). The filter
keeps each row's vector in its context as a Drake numeric parameter and binds
the row, once per context and whenever the vector changes, to the shape of that
vector: one built filter then serves obstacles of any size and place.

**Inputs of a row.** A row may need a signal of the filter's diagram, such as
the motion of an obstacle (:class:`~ptsf_drake.barriers.MovingBarrier`). Its
barrier lists them in ``input_ports()`` (port name -> size); the filter
declares those input ports and binds the row with a third argument,
``bind_row(plant, points, inputs)``: ``inputs[name]`` is an array the filter
fills with the port's value before every tick's rows.
"""

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import numpy as np

from ptsf_drake.errors import ConfigurationError

RowFunction = Callable[
    [np.ndarray, np.ndarray, np.ndarray, Sequence[np.ndarray], Sequence[np.ndarray]],
    tuple[float, float, float],
]
"""``fill_row(b, q, v, P, K) -> (h, hdot, hddot_drift)``: a row bound to a plant."""


class Barrier(ABC):
    """A C2 function h(p) whose zero super-level set is safe."""

    name: str = "barrier"

    h_unit: str | None = None
    """The unit of h (``"m^2"`` for the sphere's |p - c|^2 - r^2, ``"m"`` for
    the plane's distance), named with h in error messages; None: unknown (a
    user's shape that does not say; a subclass that redefines h)."""

    parameter_fields: tuple[tuple[str, tuple[int, ...]], ...] = ()
    """The obstacle's geometry: (constructor keyword, array shape) pairs, in
    the order of :meth:`parameters`. Empty: the geometry is fixed when the
    filter is built (the default for a user's shape)."""

    inflated_field: str | None = None
    """The field of ``parameter_fields`` that :meth:`inflated` grows."""

    inflation_m: float = 0.0
    """How far this shape was grown (by :meth:`inflated`) from the obstacle
    its :meth:`parameters` describe."""

    block_type: "type[ShapeRows]"
    """The family of this shape's rows (:class:`ShapeRows`: its rows on many
    points at once, with array operations); :class:`GenericShapeRows`, row
    by row through :meth:`fill_row`, unless the shape defines its own."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        own = vars(cls)
        redefines_h = any(m in own for m in ("value", "gradient", "hessian"))
        if "fill_row" not in own and redefines_h:
            cls.fill_row = Barrier.fill_row  # a new h: the generic row
        if "block_type" not in own and redefines_h:
            cls.block_type = GenericShapeRows  # a new h: the generic rows
        if "h_unit" not in own and redefines_h:
            cls.h_unit = None  # a new h: the parent's unit may not be its
        if "parameter_fields" not in own and (redefines_h or "__init__" in own):
            # A new h or constructor: the parent's fields may not describe it.
            cls.parameter_fields = ()
            cls.inflated_field = None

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
        """Signed Euclidean distance of p to the surface the row guards, in
        metres: the obstacle's, grown by its clearance (box, cylinder) and by
        :meth:`inflated` (every shape: a sphere's or capsule's radius, a
        plane's offset, a box's or cylinder's clearance). Negative inside."""

    def fill_row(
        self, b: np.ndarray, p: np.ndarray, K: np.ndarray
    ) -> tuple[float, float, float]:
        """Writes ``b = dh/dp J`` (eq. 24) into ``b``; returns (h, hdot, hddot_drift).

        Args:
            b: the row to fill, shape (n,) (a row of the filter's matrix).
            p: the control point's position, shape (3,).
            K: its motion matrix ``[J, Jdot v, J v]``, shape (3, n + 2).

        ``hdot = dh/dp J v`` (eq. 45) and ``hddot_drift = v' J' H J v + dh/dp
        Jdot v``, so that ``hddot = b' nu + hddot_drift`` (eq. 22). This
        generic form evaluates :meth:`gradient`, :meth:`value` and
        :meth:`hessian`.
        """
        grad = self.gradient(p)
        h = self.value(p)
        row = grad @ K
        b[:] = row[:-2]
        jv = K[:, -1]
        return h, float(row[-1]), float(row[-2]) + float(jv @ self.hessian(p) @ jv)

    def inflated(self, radius_m: float) -> "Barrier":
        """The same obstacle grown by ``radius_m`` >= 0 (see :func:`inflated`).

        Shapes that can be grown override this; the default refuses.
        """
        raise ConfigurationError(
            f"cannot inflate {self!r}: {type(self).__name__} does not define "
            "inflated(radius_m)"
        )

    # ---- the obstacle's geometry as a parameter vector --------------------

    def parameter_layout(self) -> dict[str, tuple[int, ...]]:
        """``{field: shape}`` of :meth:`parameters`, in order (see
        :attr:`parameter_fields`)."""
        return dict(self.parameter_fields)

    def parameters(self) -> np.ndarray:
        """The obstacle's geometry as one vector (empty: none is a parameter).

        The fields of :attr:`parameter_fields`, flattened in order, of the
        obstacle as declared (before :meth:`inflated`, whose growth
        :attr:`inflation_m` stays this shape's), so every row of one obstacle
        holds the same vector.
        """
        if self.inflation_m:
            return self._declared_parameters.copy()  # set by _grown
        parts = [
            np.asarray(getattr(self, field), dtype=float).reshape(-1)
            for field, _ in self.parameter_fields
        ]
        return np.concatenate(parts) if parts else np.zeros(0)

    def geometry(self, vector=None) -> dict[str, np.ndarray | float]:
        """``{field: value}`` of a parameter vector (default: :meth:`parameters`)."""
        vector = self.parameters() if vector is None else np.asarray(vector, float)
        out, start = {}, 0
        for field, shape in self.parameter_fields:
            size = int(np.prod(shape, dtype=int))
            part = vector[start : start + size]
            out[field] = float(part[0]) if shape == (1,) else part.reshape(shape)
            start += size
        return out

    def parameter_vector(self, geometry) -> np.ndarray:
        """The parameter vector of ``{field: value}`` (the inverse of
        :meth:`geometry`; every field of :attr:`parameter_fields` given).

        Raises:
            ConfigurationError: a field is missing, unknown or of the wrong
                size (naming the obstacle and the field).
        """
        layout = self.parameter_layout()
        unknown = [k for k in geometry if k not in layout]
        missing = [k for k in layout if k not in geometry]
        if unknown or missing:
            raise ConfigurationError(
                f"obstacle {self.name!r} ({type(self).__name__}): "
                + (f"unknown fields {', '.join(unknown)}; " if unknown else "")
                + (f"missing fields {', '.join(missing)}; " if missing else "")
                + f"its parameters are {', '.join(layout) or 'none'}"
            )
        parts = []
        for field, shape in layout.items():
            try:
                value = np.asarray(geometry[field], dtype=float)
            except (TypeError, ValueError):
                value = None
            size = int(np.prod(shape, dtype=int))
            if value is None or value.size != size:
                raise ConfigurationError(
                    f"obstacle {self.name!r}: {field}={geometry[field]!r} must be "
                    f"{size} number{'s' if size > 1 else ''}"
                )
            parts.append(value.reshape(-1))
        return np.concatenate(parts) if parts else np.zeros(0)

    def with_parameters(self, vector) -> "Barrier":
        """The same kind of obstacle with the geometry ``vector``, grown by
        this shape's :attr:`inflation_m`, with its other settings and name.

        Raises:
            ConfigurationError: the vector has the wrong size, or a value is
                out of range for the shape (naming the obstacle and the value).
        """
        size = self.parameters().size
        vector = np.asarray(vector, dtype=float).reshape(-1)
        if size == 0:
            raise ConfigurationError(
                f"obstacle {self.name!r}: {type(self).__name__} has no geometry "
                "parameters"
            )
        if vector.size != size:
            raise ConfigurationError(
                f"obstacle {self.name!r}: {vector.size} parameters given; "
                f"{type(self).__name__} has {size} ("
                + ", ".join(f"{f} {s}" for f, s in self.parameter_fields)
                + ")"
            )
        try:
            shape = type(self)(**self.geometry(vector), **self._settings())
            return shape if self.inflation_m == 0 else shape.inflated(self.inflation_m)
        except ConfigurationError as e:
            raise ConfigurationError(f"obstacle {self.name!r}: {e}") from None

    def _settings(self) -> dict:
        """The constructor's other keywords (not geometry): ``name`` and the
        shape's own settings (e.g. ``smoothing_m``)."""
        return {"name": self.name}

    def _grown(self, shape: "Barrier", radius_m: float) -> "Barrier":
        """``shape``, the result of growing this one by ``radius_m``, with
        its :attr:`inflation_m` set."""
        shape._declared_parameters = self.parameters()
        shape.inflation_m = self.inflation_m + radius_m
        return shape


def motion_matrix(
    J: np.ndarray, Jdot_v: np.ndarray, v: np.ndarray, out: np.ndarray | None = None
) -> np.ndarray:
    """``K = [J, Jdot v, J v]`` of a control point, shape (3, n + 2).

    The input of :meth:`Barrier.fill_row`; written into ``out`` (Fortran
    order, so that each column is contiguous) when given.
    """
    n = J.shape[1]
    K = np.empty((3, n + 2), order="F") if out is None else out
    K[:, :n] = J
    K[:, n] = Jdot_v
    np.dot(J, v, out=K[:, n + 1])
    return K


def row_dots(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``x[i] @ y[i]`` for every row i of two (N, 3) arrays (one dot product
    each, as a single row computes it: bit for bit the same)."""
    return np.matmul(x[:, None, :], y[:, :, None])[:, 0, 0]


def row_products(g: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``g[i] @ K[i]`` (N, n + 2) of gradients g (N, 3) and motion matrices K
    (N, 3, n + 2): ``[b_i, dh/dp Jdot v, hdot]`` of every row at once."""
    return np.matmul(g[:, None, :], K)[:, 0]


class ShapeRows(ABC):
    """The rows of one shape family on many points at once (a shape's
    :attr:`Barrier.block_type`).

    Built from the shapes of its rows (one per row, all of this family),
    it stacks their parameters; :meth:`evaluate` computes every row with
    array operations. It must equal :meth:`Barrier.fill_row` of each shape
    to round-off (``tests/test_blocks.py`` checks every family).
    """

    def __init__(self, shapes: Sequence[Barrier]):
        self.shapes = list(shapes)

    @abstractmethod
    def evaluate(
        self, p: np.ndarray, K: np.ndarray, b: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Row i at the point ``p[i]`` (N, 3) with motion matrix ``K[i]`` (N,
        3, n + 2): writes ``b[i] = dh/dp J`` (eq. 24) into ``b`` (N, n) and
        returns the arrays (h, hdot, hddot_drift), each (N,)."""

    def values(self, p: np.ndarray, K: np.ndarray, b: np.ndarray) -> np.ndarray:
        """h alone of every row at the points ``p`` (N, 3), bit for bit
        :meth:`evaluate`'s (its rows need not be filled: ``K`` and ``b`` may
        be stale). Default: :meth:`evaluate`'s h; a family with a cheaper h
        overrides it."""
        return self.evaluate(p, K, b)[0]


class GenericShapeRows(ShapeRows):
    """Any shape, row by row through its :meth:`Barrier.fill_row` (for a
    shape that defines only value, gradient and Hessian: slower, exact)."""

    def evaluate(self, p, K, b):
        out = np.empty((3, len(self.shapes)))
        for i, shape in enumerate(self.shapes):
            out[:, i] = shape.fill_row(b[i], p[i], K[i])
        return out[0], out[1], out[2]


Barrier.block_type = GenericShapeRows


def format_h(row, h: float) -> str:
    """``h`` of a filter row with its unit where the row knows it (the
    shape's ``h_unit``: ``"0.0123 m^2"``), for error messages."""
    unit = getattr(row, "h_unit", None)
    if unit is None and hasattr(row, "barrier"):
        unit = getattr(row.barrier, "h_unit", None)
    return f"{h:.6g} {unit}" if unit else f"{h:.6g}"
