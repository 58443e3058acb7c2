"""Joint-limit barriers: rows of the safety filter's QP on single joints.

A joint position limit is a barrier of relative degree 2 in q itself, so it
enters the same CBF row as the obstacle barriers (errata, "one general form")
with ``hddot = +-nu_j``::

    lower:  h = q_j - (q_min + margin),  hdot =  v_j,  row   nu_j >= -k1 v_j - k0 h
    upper:  h = (q_max - margin) - q_j,  hdot = -v_j,  row  -nu_j >=  k1 v_j - k0 h

that is ``b = sigma e_j`` and ``a = -k1 hdot - k0 h`` (eqs. 23-24 with
``J = sigma e_j'``, ``H = 0``, ``Jdot v = 0``; see
:class:`JointLimitRows`). The rows use the filter's gain schedule,
so they are prescribed-time (PTSf) or exponential (ESf) like the obstacle rows
of the same filter: ``h_j(t) > 0`` for every t while the row is enforced,
given ``h_j(0) > 0`` and condition (13).

What is not guaranteed: that the rows can be enforced together. Joint-limit
rows alone are always feasible (each bounds one nu_j), and so are point rows
alone when their stacked Jacobian has full row rank (Assumption 1); mixed,
they can conflict (a joint held at its bound while a control point must
brake through that joint), and then no nu meets every row. Nor does the
fallback of eq. 29 cover the mix: ``-k1 v - J+ Jdot v`` meets a joint row
only up to ``-sigma (J+ Jdot v)_j``. The filter then uses its least-violation
relaxation (``safety_filter.py``, ``qp_status`` 3) and reports the violation.

Pass them to :class:`~ptsf_drake.safety_filter.SafetyFilter` in the same list as
the :class:`~ptsf_drake.barriers.PointBarrier` s::

    barriers = point_barriers + joint_limit_barriers(plant, margin_rad=0.05)
"""

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.blocks import RowBlock
from ptsf_drake.errors import ConfigurationError

SIDES = ("lower", "upper")


class JointLimitRows(RowBlock):
    """Every joint-limit row at once: ``b = sigma e_j``, ``h = sigma (q_j -
    limit)``, ``hdot = sigma v_j``, ``hddot_drift = 0`` (eq. 24 with ``J =
    sigma e_j'``, H = 0, ``Jdot v = 0``)."""

    def __init__(self, items, rows, plant, points, inputs):
        self.rows = np.asarray(rows, dtype=int)
        self._j = np.array([item.resolve(plant) for item in items], dtype=int)
        self._sigma = np.array([item.sign for item in items])
        self._limit = np.array([float(item.limit) for item in items])
        self._B = np.zeros((self.rows.size, plant.num_velocities()))
        self._B[np.arange(self.rows.size), self._j] = self._sigma

    def fill(self, kin, q, v, A, h, hdot, drift):
        rows, j, sigma = self.rows, self._j, self._sigma
        A[rows] = self._B
        h[rows] = sigma * (q[j] - self._limit)
        hdot[rows] = sigma * v[j]
        drift[rows] = 0.0


@dataclass(frozen=True)
class JointLimitBarrier:
    """Keeps one joint above (``side="lower"``) or below (``"upper"``) a bound.

    Attributes:
        joint: the name of a one-degree-of-freedom joint of the plant
            (revolute or prismatic).
        side: ``"lower"`` (``q_j >= limit``) or ``"upper"`` (``q_j <= limit``).
        limit: the guarded bound, in radians (or metres for a prismatic
            joint); usually the model's limit moved inwards by a margin.
        name: a label for logs (default ``"<joint>:<side>"``).
    """

    joint: str
    side: str
    limit: float
    name: str = ""

    def __post_init__(self):
        if self.side not in SIDES:
            raise ConfigurationError(
                f"side={self.side!r} is unknown; allowed: {', '.join(SIDES)}"
            )
        if not (isinstance(self.limit, int | float) and math.isfinite(self.limit)):
            raise ConfigurationError(
                f"limit={self.limit!r} of joint {self.joint!r} must be finite"
            )

    @property
    def label(self) -> str:
        return self.name or f"{self.joint}:{self.side}"

    @property
    def sign(self) -> float:
        """sigma: +1 for a lower bound, -1 for an upper bound."""
        return 1.0 if self.side == "lower" else -1.0

    def resolve(self, plant: MultibodyPlant) -> int:
        """The joint's index in q and v (they coincide on supported plants)."""
        if not plant.HasJointNamed(self.joint):
            names = [
                plant.get_joint(i).name()
                for i in plant.GetJointIndices()
                if plant.get_joint(i).num_velocities() == 1
            ]
            raise ConfigurationError(
                f"joint={self.joint!r} is not a joint of the plant; its "
                f"one-dof joints are: {', '.join(names)}"
            )
        joint = plant.GetJointByName(self.joint)
        if joint.num_velocities() != 1 or joint.num_positions() != 1:
            raise ConfigurationError(
                f"joint={self.joint!r} has {joint.num_velocities()} velocities; "
                "joint-limit barriers need one-dof joints"
            )
        if joint.position_start() != joint.velocity_start():
            raise ConfigurationError(
                f"joint={self.joint!r}: its position index "
                f"{joint.position_start()} differs from its velocity index "
                f"{joint.velocity_start()}"
            )
        return joint.velocity_start()

    block_type = JointLimitRows
    h_unit = "rad (m: prismatic)"
    """Its rows are a :class:`JointLimitRows` block (``barriers/blocks.py``)."""


def joint_limit_barriers(
    plant: MultibodyPlant,
    *,
    joints: Iterable[str] | None = None,
    margin_rad: float = 0.0,
) -> list[JointLimitBarrier]:
    """Lower and upper barriers for the finite position limits of the plant.

    Args:
        plant: a finalized plant; its joints' position limits are used.
        joints: names of the joints to guard (default: every one-dof joint
            with finite limits).
        margin_rad: how far inside the model's limits the bounds are put
            (>= 0, and less than half of each guarded joint's range).
    """
    if not (isinstance(margin_rad, int | float) and math.isfinite(margin_rad)):
        raise ConfigurationError(f"margin_rad={margin_rad!r} must be a number")
    if margin_rad < 0:
        raise ConfigurationError(f"margin_rad={margin_rad!r} must be >= 0")
    if joints is None:
        names = [
            plant.get_joint(i).name()
            for i in plant.GetJointIndices()
            if plant.get_joint(i).num_velocities() == 1
        ]
    else:
        names = list(joints)
    out = []
    for name in names:
        probe = JointLimitBarrier(joint=name, side="lower", limit=0.0)
        probe.resolve(plant)  # names a bad joint
        joint = plant.GetJointByName(name)
        lo = float(joint.position_lower_limits()[0])
        hi = float(joint.position_upper_limits()[0])
        if joints is not None and not (math.isfinite(lo) or math.isfinite(hi)):
            raise ConfigurationError(f"joint={name!r} has no finite position limit")
        if math.isfinite(lo) and math.isfinite(hi) and 2 * margin_rad >= hi - lo:
            raise ConfigurationError(
                f"margin_rad={margin_rad!r} must be less than half of joint "
                f"{name!r}'s range [{lo:g}, {hi:g}]"
            )
        if math.isfinite(lo):
            out.append(
                JointLimitBarrier(joint=name, side="lower", limit=lo + margin_rad)
            )
        if math.isfinite(hi):
            out.append(
                JointLimitBarrier(joint=name, side="upper", limit=hi - margin_rad)
            )
    return out
