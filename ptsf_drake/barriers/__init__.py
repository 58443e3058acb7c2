"""Barriers: shapes h(p) on control points, and joint-limit rows.

Every barrier gives the filter its own QP row ``b' nu >= a`` (eqs. 22-24).
The filter computes them in blocks, one family of rows at a time with array
operations (``blocks.py``): a barrier's ``block_type`` names its block, and a
shape's ``block_type`` its family (a ``ShapeRows``). To add a shape, write one
file: the :class:`Barrier` subclass (value, gradient, Hessian, distance) and,
for speed, its ``ShapeRows`` beside it (as ``sphere.py`` does); the protocol
is described in ``ptsf_drake/barriers/base.py``. Rows of relative degree 1
only (h and dh/dq, no Hessian) come from SceneGraph's signed distance
(``scene_distance.py``): the velocity filter takes them, the torque filter
refuses them (their block's ``second_order`` is False). The exact distance
to a convex polytope (a Convex's or Mesh's hull, a Box) on a control point:
``polytope.py``. The velocity
filter's curvature bound of every row (lambda of its sampled-data margin):
:func:`row_curvature_bounds` (``curvature.py``). Obstacles from a depth camera's point
cloud: sphere rows of its voxels, refilled every tick (``point_cloud.py``).
"""

from ptsf_drake.barriers.base import Barrier, RowFunction, motion_matrix
from ptsf_drake.barriers.curvature import CurvatureBoundError, row_curvature_bounds
from ptsf_drake.barriers.joint_limit import JointLimitBarrier, joint_limit_barriers
from ptsf_drake.barriers.moving import MovingBarrier, MovingSphereBarrier
from ptsf_drake.barriers.plane import PlaneBarrier
from ptsf_drake.barriers.point import (
    PointBarrier,
    inflated,
    whole_arm_barriers,
)
from ptsf_drake.barriers.point_cloud import (
    PointCloudObstacle,
    point_cloud_barriers,
)
from ptsf_drake.barriers.polytope import ConvexPolytope, PolytopeBarrier
from ptsf_drake.barriers.scene_distance import SceneDistanceBarrier
from ptsf_drake.barriers.self_collision import (
    SelfCollisionBarrier,
    SelfCollisionBlock,
    self_collision_rows,
)
from ptsf_drake.barriers.smooth import (
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    smooth_square,
)
from ptsf_drake.barriers.sphere import SphereBarrier

__all__ = [
    "Barrier",
    "BoxBarrier",
    "CapsuleBarrier",
    "ConvexPolytope",
    "CurvatureBoundError",
    "CylinderBarrier",
    "JointLimitBarrier",
    "MovingBarrier",
    "MovingSphereBarrier",
    "PlaneBarrier",
    "PointBarrier",
    "PointCloudObstacle",
    "PolytopeBarrier",
    "RowFunction",
    "SceneDistanceBarrier",
    "SelfCollisionBarrier",
    "SelfCollisionBlock",
    "SphereBarrier",
    "inflated",
    "joint_limit_barriers",
    "motion_matrix",
    "point_cloud_barriers",
    "row_curvature_bounds",
    "self_collision_rows",
    "smooth_square",
    "whole_arm_barriers",
]
