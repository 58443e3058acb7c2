"""The revolute chain that moves a point of a body: the lengths ``L_i`` that
bound the point's speed (``|dp/dq_i| <= L_i``) and acceleration (V2).

Used by the curvature bounds (``curvature.py``) and by the broadphase of
the SceneGraph rows (``scene_distance.py``).
"""

import itertools
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.errors import ConfigurationError

GIVE = "given={label: lambda}"
"""How a caller of :func:`row_curvature_bounds` gives a row's bound itself."""


class CurvatureBoundError(ConfigurationError):
    """A row whose curvature bound cannot be computed.

    Attributes:
        reason: why not.
        options: the keyword options that resolve it (besides giving the
            row's bound), as ``name=value`` text.
        row, label: the row's index and label (None until known).
    """

    def __init__(self, reason: str, options=(), *, row=None, label=None, give=GIVE):
        self.reason, self.options = reason, tuple(options)
        self.row, self.label = row, label
        super().__init__(self.Describe(give))

    def Describe(self, give: str) -> str:
        """The message, with ``give`` the caller's way to give a bound."""
        where = "a row" if self.row is None else f"row {self.row}"
        if self.label:
            where += f" ({self.label})"
        ways = ", or ".join((*self.options, give))
        return (
            f"{where}: {self.reason}; resolve it with {ways} "
            "(a bound of 0 means no guarantee between samples)"
        )

    def At(self, row: int, label, give: str = GIVE) -> "CurvatureBoundError":
        """The same error for row ``row`` labelled ``label``."""
        return CurvatureBoundError(
            self.reason, self.options, row=row, label=label, give=give
        )


@dataclass(frozen=True)
class Chain:
    """The revolute joints that move a point Q of a body, base first.

    Attributes:
        joints: the joints' indices (``JointIndex`` as int), base first.
        velocities: each joint's index in v.
        lengths_m: ``L_i``, a bound on ``|p_Q - o_i|`` for every q: the sum of
            the fixed distances along the chain from joint i's origin o_i to
            Q, plus the radius of the geometry Q stands for.
        base_m: the first joint's origin, fixed in the world (Q itself for
            an empty chain, a point on a body welded to the world).
        axes: each joint's unit axis in the world at the default
            configuration (the dot products of neighbours are constant).
    """

    joints: tuple[int, ...]
    velocities: tuple[int, ...]
    lengths_m: np.ndarray
    base_m: np.ndarray
    axes: np.ndarray

    @property
    def reach_m(self) -> float:
        """A bound on ``|p_Q - base_m|`` for every q (``L_1``)."""
        return float(self.lengths_m[0]) if self.joints else 0.0


def _parent_joint(plant: MultibodyPlant, body):
    for index in plant.GetJointIndices():
        joint = plant.get_joint(index)
        if joint.child_body().index() == body.index():
            return joint
    raise ConfigurationError(f"body {body.name()!r} has no joint to its parent")


def point_chain(
    plant: MultibodyPlant, body, p_BQ, radius_m: float = 0.0, what: str = ""
) -> Chain:
    """The :class:`Chain` of the point ``p_BQ`` (in the body's frame) of
    ``body``; ``radius_m`` is added to every L_i (a geometry of that radius
    around Q). Prismatic and multi-dof joints are refused (naming ``what``)."""
    context = plant.CreateDefaultContext()
    joints = []
    b = body
    while b.index() != plant.world_body().index():
        joint = _parent_joint(plant, b)
        nv = joint.num_velocities()
        if nv == 1 and joint.type_name() == "revolute":
            joints.append(joint)
        elif nv != 0:
            raise CurvatureBoundError(
                f"joint {joint.name()!r} ({joint.type_name()}, {nv} velocities) "
                "is not revolute; the curvature bound is for chains of revolute "
                "joints",
                label=what or body.name(),
            )
        b = joint.parent_body()
    joints.reverse()
    X_WB = plant.EvalBodyPoseInWorld(context, body)
    p_WQ = X_WB @ np.asarray(p_BQ, dtype=float)
    frames = [j.frame_on_child().CalcPoseInWorld(context) for j in joints]
    origins = [X.translation() for X in frames] + [p_WQ]
    steps = np.array([np.linalg.norm(b - a) for a, b in itertools.pairwise(origins)])
    lengths = np.cumsum(steps[::-1])[::-1] + radius_m if joints else np.zeros(0)
    axes = np.array(
        [
            X.rotation().matrix() @ j.revolute_axis()
            for X, j in zip(frames, joints, strict=True)
        ]
    ).reshape(-1, 3)
    return Chain(
        joints=tuple(int(j.index()) for j in joints),
        velocities=tuple(j.velocity_start() for j in joints),
        lengths_m=lengths,
        base_m=origins[0],
        axes=axes,
    )
