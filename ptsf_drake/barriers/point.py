"""Barriers on control points: a shape's row on a point, and whole-arm rows."""

from collections.abc import Sequence
from dataclasses import dataclass

from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.base import Barrier, RowFunction
from ptsf_drake.checks import as_nonnegative
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint


@dataclass(frozen=True)
class PointBarrier:
    """A barrier h(p) applied to one control point of the plant."""

    barrier: Barrier
    point: ControlPoint
    name: str = ""
    """A label for logs and plots (default: the barrier's name)."""

    @property
    def label(self) -> str:
        return self.name or self.barrier.name

    def bind_row(
        self, plant: MultibodyPlant, points: list[ControlPoint]
    ) -> RowFunction:
        """This barrier's row in a filter on ``plant`` (see ``barriers/base.py``).

        Appends ``point`` to ``points`` unless it is there already and returns
        ``fill_row(b, q, v, P, K) -> (h, hdot, hddot_drift)``: the shape's
        :meth:`Barrier.fill_row` at the point's ``P[k]`` and ``K[k]``.
        """
        if self.point not in points:
            points.append(self.point)
        k = points.index(self.point)
        shape_row = self.barrier.fill_row

        def fill_row(b, q, v, P, K):
            return shape_row(b, P[k], K[k])

        return fill_row


def inflated(barrier: Barrier, radius_m: float) -> Barrier:
    """The same obstacle grown by ``radius_m`` (for a point standing for a link).

    A control point on a link's axis stands for a ball of the link's radius:
    keeping the point ``radius_m`` farther away keeps that ball out. Returns
    ``barrier`` itself for 0, else ``barrier.inflated(radius_m)``
    (:meth:`Barrier.inflated`, which each shape defines).
    """
    r = as_nonnegative(radius_m, "radius_m")
    return barrier if r == 0 else barrier.inflated(r)


def whole_arm_barriers(
    obstacles: Sequence[Barrier],
    points: Sequence[ControlPoint],
    *,
    radii_m: Sequence[float] | None = None,
) -> list[PointBarrier]:
    """Every obstacle on every control point: one QP row per (obstacle, point).

    Args:
        obstacles: barrier shapes (each with a distinct ``name``).
        points: control points along the arm, e.g. elbow, forearm, wrist, tool.
        radii_m: optional, one per point: the obstacle is grown by it for
            that point (see :func:`inflated`), so a point on a link's axis
            keeps the link's surface out.

    Rows are labelled ``"<obstacle>@<frame>"`` (with ``#k`` when a frame
    holds several points) and ordered obstacle-major.
    """
    points = list(points)
    radii = [0.0] * len(points) if radii_m is None else [float(r) for r in radii_m]
    if len(radii) != len(points):
        raise ConfigurationError(
            f"radii_m has {len(radii)} entries; it needs one per point ({len(points)})"
        )
    frames = [p.frame for p in points]
    labels = [
        f"{p.frame}#{frames[:k].count(p.frame)}"
        if frames.count(p.frame) > 1
        else p.frame
        for k, p in enumerate(points)
    ]
    return [
        PointBarrier(
            barrier=inflated(shape, r), point=point, name=f"{shape.name}@{lab}"
        )
        for shape in obstacles
        for point, r, lab in zip(points, radii, labels, strict=True)
    ]
