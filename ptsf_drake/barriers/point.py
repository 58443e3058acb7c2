"""Barriers on control points: a shape's row on a point, and whole-arm rows."""

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ptsf_drake.barriers.base import Barrier
from ptsf_drake.barriers.blocks import PointRows
from ptsf_drake.barriers.moving import MOTION_SIZE, MovingBarrier
from ptsf_drake.checks import as_nonnegative
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint


@dataclass(frozen=True)
class PointBarrier:
    """A barrier h(p) applied to one control point of the plant.

    Its row is the shape's (``barriers/base.py``) at the point; the filter
    computes the rows of all the barriers of one shape family together
    (:class:`~ptsf_drake.barriers.blocks.PointRows`).
    """

    block_type = PointRows

    barrier: Barrier
    point: ControlPoint
    name: str = ""
    """A label for logs and plots (default: the barrier's name)."""

    @property
    def label(self) -> str:
        return self.name or self.barrier.name

    def parameters(self) -> np.ndarray:
        """The obstacle's geometry vector (:meth:`Barrier.parameters`); the
        filter keeps it in its context as a numeric parameter."""
        return self.barrier.parameters()

    def with_parameters(self, vector) -> "PointBarrier":
        """The same row on another geometry (:meth:`Barrier.with_parameters`)."""
        return dataclasses.replace(self, barrier=self.barrier.with_parameters(vector))

    def input_ports(self) -> dict[str, int]:
        """``{"<obstacle>_motion": 9}`` for a moving obstacle, else ``{}``."""
        if isinstance(self.barrier, MovingBarrier):
            return {self.barrier.motion_port: MOTION_SIZE}
        return {}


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
