"""Barriers on control points: the CBF row of eqs. 22-24, and whole-arm rows."""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ptsf_drake.barriers.base import Barrier
from ptsf_drake.barriers.plane import PlaneBarrier
from ptsf_drake.barriers.smooth import BoxBarrier, CapsuleBarrier, CylinderBarrier
from ptsf_drake.barriers.sphere import SphereBarrier
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, PointKinematics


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


def barrier_row(
    barrier: Barrier, kin: PointKinematics, v: np.ndarray, k1: float, k0: float
) -> tuple[float, np.ndarray, float, float]:
    """One QP row ``b' nu >= a`` of eqs. 22-24 (or 58); returns (a, b, h, hdot)."""
    p = kin.p
    grad = barrier.gradient(p)
    Jv = kin.J @ v
    h = barrier.value(p)
    hdot = float(grad @ Jv)  # eq. 45
    b = grad @ kin.J  # eq. 24
    a = -float(Jv @ barrier.hessian(p) @ Jv) - float(grad @ kin.Jdot_v)
    a -= k1 * hdot + k0 * h  # eq. 23 (PTSf) or eq. 58 (ESf)
    return a, b, h, hdot


def inflated(barrier: Barrier, radius_m: float) -> Barrier:
    """The same obstacle grown by ``radius_m`` (for a point standing for a link).

    A control point on a link's axis stands for a ball of the link's radius:
    keeping the point ``radius_m`` farther away keeps that ball out.
    """
    r = float(radius_m)
    if not (math.isfinite(r) and r >= 0):
        raise ConfigurationError(f"radius_m={radius_m!r} must be finite and >= 0")
    if r == 0:
        return barrier
    b = barrier
    if isinstance(b, SphereBarrier):
        return SphereBarrier(center_m=b.center_m, radius_m=b.radius_m + r, name=b.name)
    if isinstance(b, PlaneBarrier):
        return PlaneBarrier(normal=b.normal, offset_m=b.offset_m + r, name=b.name)
    if isinstance(b, CapsuleBarrier):
        return CapsuleBarrier(
            start_m=b.start_m,
            end_m=b.end_m,
            radius_m=b.radius_m + r,
            smoothing_m=b.smoothing_m,
            name=b.name,
        )
    if isinstance(b, BoxBarrier):
        return BoxBarrier(
            center_m=b.center_m,
            half_extents_m=b.half_extents_m,
            R_WB=b.R_WB,
            clearance_m=b.clearance_m + r,
            smoothing_m=b.smoothing_m,
            name=b.name,
        )
    if isinstance(b, CylinderBarrier):
        return CylinderBarrier(
            start_m=b.start_m,
            end_m=b.end_m,
            radius_m=b.radius_m,
            clearance_m=b.clearance_m + r,
            smoothing_m=b.smoothing_m,
            name=b.name,
        )
    raise ConfigurationError(f"cannot inflate {b!r}: unknown barrier type")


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
