"""Row blocks: the filter's rows, one family at a time, with array operations.

A filter's barriers are grouped into blocks (:func:`build_row_set`): all the
rows of one family, e.g. every (control point, sphere) pair, computed at once.
A block fills, for its rows ``rows`` (their indices among the filter's
barriers), ``A[rows] = b_i`` (eq. 24), ``h``, ``hdot`` and ``drift`` (hddot
at nu = 0, eq. 22) from the stacked kinematics ``kin`` of the filter's N
control points (``kin.P`` (N, 3), ``kin.J`` (N, 3, n), ``kin.Jdot_v``,
``kin.Jv`` (N, 3) and the motion matrices ``kin.K`` (N, 3, n + 2),
:class:`~ptsf_drake.robot_terms.RobotTerms`); the filter adds the gains.

Which block a barrier belongs to is its class's ``block_type``:

- :class:`PointRows` for a :class:`~ptsf_drake.barriers.PointBarrier`: one
  block per shape family (the shape's :attr:`Barrier.block_type
  <ptsf_drake.barriers.Barrier.block_type>`, a
  :class:`~ptsf_drake.barriers.base.ShapeRows`), static or moving (the
  obstacle's motion from its input port, ``barriers/moving.py``);
- ``JointLimitRows`` for a :class:`~ptsf_drake.barriers.JointLimitBarrier`;
- :class:`BoundRows` for any other object with ``bind_row`` (row by row, the
  protocol of ``barriers/base.py``).

A ``block_type`` is a :class:`RowBlock` subclass with the class methods
``group_key(item)`` (barriers with equal keys share one block),
``control_points(item)`` (the points its rows read, registered in barrier
order) and the constructor ``(items, rows, plant, points, inputs)``; its
class attribute ``second_order`` says whether it gives ``hddot_drift``.
"""

from abc import ABC, abstractmethod
from collections.abc import Hashable, Mapping, Sequence

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.moving import MovingBarrier
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint


def _index(rows: np.ndarray) -> slice | np.ndarray:
    """A slice for consecutive rows (a view of A), else the index array."""
    if rows.size and np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size)):
        return slice(int(rows[0]), int(rows[0]) + rows.size)
    return rows


class RowBlock(ABC):
    """One family of rows, filled with array operations over all its pairs."""

    rows: np.ndarray
    """The indices of its rows among the filter's barriers (barrier order)."""

    second_order: bool = True
    """Whether its rows give ``hddot_drift`` (eq. 22), as the torque filter
    needs. False for rows with h and dh/dq only (relative degree 1, e.g.
    ``scene_distance.py``): the torque filter refuses them."""

    @classmethod
    def group_key(cls, item) -> Hashable:
        """Barriers with equal keys are rows of one block (default: the class)."""
        return cls

    @classmethod
    def control_points(cls, item) -> Sequence[ControlPoint]:
        """The control points the item's row reads (default: none)."""
        return ()

    @abstractmethod
    def fill(self, kin, q, v, A, h, hdot, drift) -> None:
        """Writes ``A[rows] = b_i`` (eq. 24), ``h[rows]``, ``hdot[rows]`` and
        ``drift[rows]`` (hddot at nu = 0, eq. 22) at the state (q, v)."""

    positions_only: bool = False
    """Whether :meth:`values` gives its h from the control points' positions
    ``kin.P`` (and q) alone, the Jacobians in ``kin`` stale."""

    def values(self, kin, q, A, h) -> None:
        """Writes ``h[rows]`` alone (as :meth:`fill` would, bit for bit) when
        :attr:`positions_only`; ``A`` is scratch."""
        raise NotImplementedError(f"{type(self).__name__} fills its rows whole")


_BY_ROW = 2
"""A static block of at most this many rows is filled row by row with each
shape's :meth:`~ptsf_drake.barriers.Barrier.fill_row` (equal to its kernel's
rows bit for bit for the sphere and the plane, ``tests/test_blocks.py``):
fewer numpy calls than the array operations on so few rows; unless its
kernel's ``row_by_row`` is False (the box's: its kernel costs less than
its rows one by one, from one row on)."""


def _gather(K: np.ndarray, k: np.ndarray) -> np.ndarray:
    """``K[k]`` with each 3 x (n + 2) matrix Fortran-ordered, as the
    filter's (so that the rows' products match a single point's)."""
    return np.take(K.transpose(0, 2, 1), k, axis=0).transpose(0, 2, 1)


class PointRows(RowBlock):
    """(control point, shape) rows of one shape family: the shape's
    :class:`~ptsf_drake.barriers.base.ShapeRows` at each row's point.

    A moving obstacle's row (:class:`~ptsf_drake.barriers.MovingBarrier`) is
    its shape's at ``p - c`` with ``K = [J, Jdot v - cddot, J v - cdot]``
    (``barriers/moving.py``), ``(c, cdot, cddot)`` read from ``inputs``.
    """

    @classmethod
    def group_key(cls, item):
        shape = item.barrier
        moving = isinstance(shape, MovingBarrier)
        inner = shape.shape if moving else shape
        return (cls, type(inner).block_type, moving)

    @classmethod
    def control_points(cls, item):
        return (item.point,)

    def __init__(
        self,
        items: Sequence,
        rows,
        plant: MultibodyPlant,
        points: Sequence[ControlPoint],
        inputs: Mapping[str, np.ndarray],
    ):
        self.rows = np.asarray(rows, dtype=int)
        self._at = _index(self.rows)
        self._k = np.array([points.index(item.point) for item in items], dtype=int)
        self._all_points = np.array_equal(self._k, np.arange(len(points)))
        shapes = [item.barrier for item in items]
        self._motions = None
        if isinstance(shapes[0], MovingBarrier):
            ports = [shape.motion_port for shape in shapes]
            missing = sorted({port for port in ports if port not in inputs})
            if missing:
                raise ConfigurationError(
                    f"{items[0].label}: a moving obstacle's rows need the inputs "
                    f"{', '.join(missing)}"
                )
            names = list(dict.fromkeys(ports))
            self._motions = [inputs[name] for name in names]  # refilled every tick
            self._motion_of_row = np.array([names.index(p) for p in ports])
            shapes = [shape.shape for shape in shapes]
        self.kernel = type(shapes[0]).block_type(shapes)
        self._b = np.zeros((self.rows.size, plant.num_velocities()))
        self._by_row = (
            list(zip(self.rows.tolist(), self._k.tolist(), shapes, strict=True))
            if self._motions is None
            and self.rows.size <= _BY_ROW
            and getattr(self.kernel, "row_by_row", True)
            else None
        )
        self._views = None

    positions_only = True  # a shape's h reads its point's position alone

    def _row_views(self, A, kin):
        """Each row's (index, A row, p, K, fill_row), made once per workspace."""
        views = self._views
        if views is None or views[0] is not A or views[1] is not kin:
            P, K = kin.P, kin.K
            views = self._views = (
                A,
                kin,
                [(i, A[i], P[k], K[k], s.fill_row) for i, k, s in self._by_row],
            )
        return views[2]

    def _points(self, kin):
        """The rows' points and motion matrices (relative to a moving
        obstacle's)."""
        if self._motions is None and self._all_points:
            return kin.P, kin.K
        p, K = kin.P[self._k], _gather(kin.K, self._k)
        if self._motions is not None:
            motion = np.array(self._motions)[self._motion_of_row]
            p = p - motion[:, 0:3]
            K[:, :, -2] -= motion[:, 6:9]
            K[:, :, -1] -= motion[:, 3:6]
        return p, K

    def fill(self, kin, q, v, A, h, hdot, drift):
        if self._by_row is not None:
            for i, b, p, K, fill_row in self._row_views(A, kin):
                h[i], hdot[i], drift[i] = fill_row(b, p, K)
            return
        p, K = self._points(kin)
        at = self._at
        b = A[at] if isinstance(at, slice) else self._b
        h[at], hdot[at], drift[at] = self.kernel.evaluate(p, K, b)
        if b is self._b:
            A[at] = b

    def values(self, kin, q, A, h):
        if self._by_row is not None:
            for i, b, p, K, fill_row in self._row_views(A, kin):
                h[i] = fill_row(b, p, K)[0]
            return
        p, K = self._points(kin)
        h[self._at] = self.kernel.values(p, K, self._b)


class BoundRows(RowBlock):
    """Rows of objects with ``bind_row`` (``barriers/base.py``), one by one:
    each row's ``fill_row(b, q, v, P, K)`` with ``P[k]`` and ``K[k]`` of
    every control point."""

    def __init__(self, functions: Sequence, rows):
        self.rows = np.asarray(rows, dtype=int)
        self.functions = list(functions)

    def fill(self, kin, q, v, A, h, hdot, drift):
        P, K = list(kin.P), list(kin.K)
        for i, fill_row in zip(self.rows.tolist(), self.functions, strict=True):
            h[i], hdot[i], drift[i] = fill_row(A[i], q, v, P, K)


def block_type_of(item) -> type[RowBlock] | None:
    """The item's ``block_type``, or None for an object with only ``bind_row``
    (its rows are a :class:`BoundRows`)."""
    block = getattr(item, "block_type", None)
    if isinstance(block, type) and issubclass(block, RowBlock):
        return block
    if callable(getattr(item, "bind_row", None)):
        return None
    raise TypeError(
        f"{item!r} is not a barrier of the filter: it has neither a block_type "
        "(a RowBlock) nor a bind_row method"
    )


def input_ports_of(item) -> dict[str, int]:
    """The input ports a barrier's rows read (``input_ports()``, or none)."""
    ports = getattr(item, "input_ports", None)
    return dict(ports()) if callable(ports) else {}


class RowSet:
    """The rows of a filter on ``plant``: its barriers grouped into blocks.

    ``points`` are the distinct control points the rows read, in order of
    first use (the order of the stacked kinematics); ``inputs[name]`` the
    arrays the filter refills with its input ports' values before each tick.
    A copy (a cloned context) is built anew, with the inputs' values.
    """

    def __init__(
        self, plant: MultibodyPlant, items: Sequence, input_sizes: Mapping[str, int]
    ):
        self.items = list(items)
        self.inputs = {name: np.zeros(size) for name, size in input_sizes.items()}
        self.points: list[ControlPoint] = []
        groups: dict = {}
        bound_rows, bound_functions = [], []
        for i, item in enumerate(self.items):
            block = block_type_of(item)
            if block is None:  # bound now, so its points keep barrier order
                bound_rows.append(i)
                bound_functions.append(
                    item.bind_row(plant, self.points, self.inputs)
                    if input_ports_of(item)
                    else item.bind_row(plant, self.points)
                )
                continue
            for point in block.control_points(item):
                if point not in self.points:
                    self.points.append(point)
            groups.setdefault(block.group_key(item), (block, []))[1].append(i)
        blocks = [
            block([self.items[i] for i in rows], rows, plant, self.points, self.inputs)
            for block, rows in groups.values()
        ]
        if bound_rows:
            blocks.append(BoundRows(bound_functions, bound_rows))
        self.blocks: list[RowBlock] = sorted(blocks, key=lambda b: int(b.rows[0]))
        self.positions_only = all(b.positions_only for b in self.blocks)
        """Whether :meth:`values` can give every h from the points' positions."""
        self._plant = plant
        self._input_sizes = dict(input_sizes)

    def fill(self, kin, q, v, A, h, hdot, drift) -> None:
        """Every block's rows (:meth:`RowBlock.fill`)."""
        for block in self.blocks:
            block.fill(kin, q, v, A, h, hdot, drift)

    def values(self, kin, q, A, h) -> None:
        """Every h alone (:meth:`RowBlock.values`; :attr:`positions_only`),
        ``A`` scratch."""
        for block in self.blocks:
            block.values(kin, q, A, h)

    def __deepcopy__(self, memo):
        out = RowSet(self._plant, self.items, self._input_sizes)
        for name, value in self.inputs.items():
            out.inputs[name][:] = value
        return out


def build_row_set(plant, items, input_sizes=None) -> RowSet:
    """The :class:`RowSet` of ``items`` on ``plant`` (input sizes: every
    port the rows read, checked to agree)."""
    if input_sizes is None:
        input_sizes = {}
        for item in items:
            for name, size in input_ports_of(item).items():
                if input_sizes.setdefault(name, size) != size:
                    raise ConfigurationError(
                        f"the rows read input port {name!r} with sizes "
                        f"{input_sizes[name]} and {size}"
                    )
    return RowSet(plant, items, input_sizes)


__all__ = [
    "BoundRows",
    "PointRows",
    "RowBlock",
    "RowSet",
    "block_type_of",
    "build_row_set",
]
