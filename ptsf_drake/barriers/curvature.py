r"""The curvature bound of every family of rows: lambda of the sampled-data margin.

The velocity filter holds a command v over a period dt; along it ``phi(s) =
h(q + s v)`` and the margin ``mu = (dt / 2) lambda v_max^2`` keeps h >= 0
between samples if

.. math:: \lambda \ge \max\big(0, -\phi''(s)\big) / |v|^2
          \quad\text{for every } q, v            (V1)

(``docs/velocity.md``, "The curvature bound of each family", where each
bound below is derived; the equation numbers V1-V9 are that section's).
:func:`row_curvature_bounds` gives one lambda per row from the plant and the
row. Every bound is a quadratic form ``|v|' M |v|`` of the joint speeds with a
non-negative M, and lambda is M's largest eigenvalue:

- a point's acceleration along v (V2): ``|d2p/dq2 [v, v]| <= |v|' D |v|``,
  ``D_ij = L_deeper(i,j)``, L_i the distance along the chain from joint i's
  origin to the point (:func:`point_curvature_bound`); for two points (a
  self-collision pair, a robot-robot distance) D of their difference (V5);
- a shape h(p) with a PSD Hessian (V3): ``-phi'' <= max|dh/dp| |p''|``, the
  gradient's bound over the ball the point can reach (V4);
- the exact distance to a convex polytope (``polytope.py``, V9): convex and
  1-Lipschitz, so ``lambda = kappa`` (its ``gradient_bound`` is 1) everywhere,
  across every switch of the closest feature and inside too;
- a distance from SceneGraph (V6-V7): 1 times the material witness points'
  acceleration (each geometry's farthest point), plus the witness point
  sliding over a curved robot geometry: ``R_max |omega|^2``, R_max its
  largest radius of curvature (an ellipsoid's ``a_max^2 / a_min``) and
  ``|omega|^2 <= |v|' G |v|`` (V8).

Joint limits are linear in q: 0. A lambda of 0 means "no guarantee between
samples": the filter then enforces the continuous-time row only. A row
with no computed bound raises :class:`CurvatureBoundError`, which names the
row and the options that resolve it.
"""

import math
from collections.abc import Mapping, Sequence

import numpy as np
from pydrake.geometry import Box, Capsule, Convex, Cylinder, Ellipsoid, Mesh, Sphere
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.chain import GIVE, Chain, CurvatureBoundError, point_chain
from ptsf_drake.barriers.joint_limit import JointLimitBarrier
from ptsf_drake.barriers.moving import MovingBarrier
from ptsf_drake.barriers.plane import PlaneBarrier
from ptsf_drake.barriers.point import PointBarrier
from ptsf_drake.barriers.scene_distance import SceneDistanceBarrier
from ptsf_drake.barriers.self_collision import SelfCollisionBarrier
from ptsf_drake.barriers.smooth import BoxBarrier, CapsuleBarrier, CylinderBarrier
from ptsf_drake.barriers.sphere import SphereBarrier
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, resolve_frame

KINKS = ("raise", "between")
"""What :func:`row_curvature_bounds` does with a SceneGraph row whose robot
geometry has edges or flat sides (Box, Capsule, Cylinder, Convex, Mesh):
``"raise"`` (no finite bound exists where the closest feature switches) or
``"between"`` (the bound between those switches, which the margin then
covers and the switches not)."""


# ---- the kinematic chain of a point (barriers/chain.py) --------------------------


def control_point_chain(plant: MultibodyPlant, point: ControlPoint, what="") -> Chain:
    """The :class:`Chain` of a control point (its frame may be offset from its
    body)."""
    frame = resolve_frame(plant, point.frame)
    X_BF = frame.CalcPoseInBodyFrame(plant.CreateDefaultContext())
    return point_chain(
        plant, frame.body(), X_BF @ np.asarray(point.p_BQ, float), what=what
    )


def pair_matrix(nv: int, a: Chain, b: Chain | None = None) -> np.ndarray:
    """D (nv x nv, V2 and V5): ``|d2(p_a - p_b)/dq2 [v, v]| <= |v|' D |v|``.

    ``d2p/dq_j dq_i = w_j x (w_i x (p - o_i))`` (j before i) has norm at most
    L_i, and ``D_ij`` is the deeper joint i's L_i. For two points, pass the
    chains without their common joints (:func:`relative_chains`): joints on
    different branches do not mix.
    """
    D = np.zeros((nv, nv))
    for chain in (a,) if b is None else (a, b):
        for i in range(len(chain.joints)):
            for j in range(i + 1):
                vi, vj = chain.velocities[i], chain.velocities[j]
                D[vi, vj] = D[vj, vi] = chain.lengths_m[i]
    return D


def _common(a: Chain, b: Chain) -> int:
    """How many joints the two chains share (a common prefix: a tree)."""
    k = 0
    while k < min(len(a.joints), len(b.joints)) and a.joints[k] == b.joints[k]:
        k += 1
    return k


def _tail(chain: Chain, k: int) -> Chain:
    return Chain(
        joints=chain.joints[k:],
        velocities=chain.velocities[k:],
        lengths_m=chain.lengths_m[k:],
        base_m=chain.base_m,
        axes=chain.axes[k:],
    )


def relative_chains(a: Chain, b: Chain) -> tuple[Chain, Chain]:
    """The two chains without their common joints (V5): those move both
    points as one rigid body, which changes no distance between them."""
    k = _common(a, b)
    return _tail(a, k), _tail(b, k)


def _pair_distance_bound(a: Chain, b: Chain) -> float:
    """A bound on ``|p_a - p_b|`` for every q: through the last common joint's
    origin, or through both bases."""
    k = _common(a, b)
    if k:
        return float(a.lengths_m[k - 1] + b.lengths_m[k - 1])
    return float(np.linalg.norm(a.base_m - b.base_m) + a.reach_m + b.reach_m)


def _spin_matrix(nv: int, chain: Chain) -> np.ndarray:
    """G (V8): ``|omega|^2 = sum v_i v_j w_i.w_j <= |v|' G |v|`` for the body
    at the chain's end, ``G_ij = |w_i . w_j|`` for neighbours (constant: both
    axes are fixed on the body between them) and 1 otherwise."""
    G = np.zeros((nv, nv))
    k = len(chain.joints)
    for i in range(k):
        for j in range(k):
            if abs(i - j) == 1:
                value = abs(float(chain.axes[i] @ chain.axes[j]))
            else:
                value = 1.0
            G[chain.velocities[i], chain.velocities[j]] = value
    return G


def _largest_eigenvalue(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(M)[-1]) if M.size and M.any() else 0.0


def point_curvature_bound(plant: MultibodyPlant, point: ControlPoint) -> float:
    """kappa >= ``|v' (d2p/dq2) v| / |v|^2`` of a control point for every q
    (V2): D's largest eigenvalue. Equal to ``chain_curvature_bound``."""
    chain = control_point_chain(plant, point)
    return _largest_eigenvalue(pair_matrix(plant.num_velocities(), chain))


# ---- the gradient of a shape over a ball (V4) ----------------------------------


def _segment_distance(o, start, axis, length) -> float:
    t = float(np.clip(axis @ (o - start), 0.0, length))
    return float(np.linalg.norm(o - start - t * axis))


def _box_distance(o, shape: BoxBarrier) -> float:
    x = shape.R_WB.T @ (o - shape.center_m)
    return float(np.linalg.norm(np.maximum(np.abs(x) - shape.half_extents_m, 0.0)))


def _cylinder_distance(o, shape: CylinderBarrier) -> float:
    r = o - shape.start_m
    t = float(shape.axis @ r) - 0.5 * shape.length_m
    rho = float(np.linalg.norm(r - (t + 0.5 * shape.length_m) * shape.axis))
    s = np.array([rho - shape.radius_m, abs(t) - 0.5 * shape.length_m])
    return float(np.linalg.norm(np.maximum(s, 0.0)))


def _sphere_gradient(shape: SphereBarrier, o, r) -> float:
    return 2.0 * (float(np.linalg.norm(o - shape.center_m)) + r)  # |2 (p - c)|


def _plane_gradient(shape: PlaneBarrier, o, r) -> float:
    return float(np.linalg.norm(shape.normal))


def _box_gradient(shape: BoxBarrier, o, r) -> float:
    # psi'(s) <= 2 max(s, 0) + delta / 2 per axis (smooth.py's spline).
    return 2.0 * (_box_distance(o, shape) + r) + math.sqrt(3.0) * shape.smoothing_m / 2


def _capsule_gradient(shape: CapsuleBarrier, o, r) -> float:
    d = _segment_distance(o, shape.start_m, shape.axis, shape.length_m)
    return 2.0 * (d + r) + shape.smoothing_m / 2.0


def _cylinder_gradient(shape: CylinderBarrier, o, r) -> float:
    d = _cylinder_distance(o, shape)
    return 2.0 * (d + r) + math.sqrt(2.0) * shape.smoothing_m / 2.0


_GRADIENT_BOUNDS = (
    (SphereBarrier, _sphere_gradient),
    (PlaneBarrier, _plane_gradient),
    (BoxBarrier, _box_gradient),
    (CapsuleBarrier, _capsule_gradient),
    (CylinderBarrier, _cylinder_gradient),
)


def gradient_bound(shape, center_m, radius_m: float, what: str = "") -> float:
    """max ``|dh/dp|`` of a shape over the ball (``center_m``, ``radius_m``) (V4).

    The library's shapes (and subclasses that keep their h) in closed form; a
    user's shape through its own ``gradient_bound(center_m, radius_m)``.

    Raises:
        CurvatureBoundError: a shape with neither (naming what to give).
    """
    o = np.asarray(center_m, dtype=float)
    for cls, bound in _GRADIENT_BOUNDS:
        if all(
            getattr(type(shape), m) is getattr(cls, m)
            for m in ("value", "gradient", "hessian")
        ):
            return bound(shape, o, float(radius_m))
    own = getattr(shape, "gradient_bound", None)
    if callable(own):
        value = float(own(o, float(radius_m)))
        if not (math.isfinite(value) and value >= 0):
            raise ConfigurationError(
                f"{what}: {type(shape).__name__}.gradient_bound gave {value!r}; "
                "it must be a finite number >= 0"
            )
        return value
    raise CurvatureBoundError(
        f"its shape, a {type(shape).__name__}, has no computed curvature bound "
        "and no gradient_bound",
        (
            f"a method {type(shape).__name__}.gradient_bound(center_m, radius_m) "
            "-> max |dh/dp| over that ball (h's Hessian PSD, as every Barrier's)",
        ),
        label=what or None,
    )


# ---- the bound of each family ----------------------------------------------------


def _point_row(plant, item: PointBarrier, obstacle_region_m) -> float:
    what = item.label
    chain = control_point_chain(plant, item.point, what)
    if not chain.joints:
        return 0.0
    kappa = _largest_eigenvalue(pair_matrix(plant.num_velocities(), chain))  # V2
    shape, o, r = item.barrier, chain.base_m, chain.reach_m
    if isinstance(shape, MovingBarrier):
        # The shape at p - c(t), c(t) in the region: p - c in a ball (V4).
        shape = shape.shape
        if not isinstance(shape, PlaneBarrier):
            if obstacle_region_m is None:
                raise CurvatureBoundError(
                    "a moving obstacle's |dh/dp| grows with |p - c|, and no "
                    "region holds its centre",
                    (
                        "obstacle_region_m=(center_m, radius_m), a ball that "
                        "holds its centre c(t) at all times",
                    ),
                    label=what,
                )
            c, rc = obstacle_region_m
            o, r = o - np.asarray(c, float), r + float(rc)
    return kappa * gradient_bound(shape, o, r, what)  # V3


def _self_collision_row(plant, item: SelfCollisionBarrier) -> float:
    a = control_point_chain(plant, item.point_a, item.label)
    b = control_point_chain(plant, item.point_b, item.label)
    D = pair_matrix(plant.num_velocities(), *relative_chains(a, b))  # V5
    return 2.0 * _pair_distance_bound(a, b) * _largest_eigenvalue(D)  # |2 d| |d''|


def _geometry_terms(shape, kinks: str, what: str) -> tuple[np.ndarray, float, float]:
    """(the material point in G, its radius rho around it, R_max) of a robot
    geometry (V6-V7): a sphere by its centre; an ellipsoid's farthest point and
    largest radius of curvature; the others only ``between`` their kinks."""
    zero = np.zeros(3)
    if isinstance(shape, Sphere):
        return zero, 0.0, 0.0
    if isinstance(shape, Ellipsoid):
        axes = sorted((shape.a(), shape.b(), shape.c()))
        return zero, axes[2], axes[2] ** 2 / axes[0]
    if kinks != "between":
        raise CurvatureBoundError(
            f"a {type(shape).__name__} on a moving body has edges or flat sides, "
            "where SceneGraph's distance has concave kinks and no finite "
            "curvature bound (docs/velocity.md)",
            (
                "kinks='between' (the bound between the kinks)",
                "a Sphere or Ellipsoid as the robot's geometry",
            ),
            label=what,
        )
    if isinstance(shape, Box):
        return zero, 0.5 * float(np.linalg.norm(shape.size())), 0.0
    if isinstance(shape, Capsule):
        return zero, 0.5 * shape.length() + shape.radius(), shape.radius()
    if isinstance(shape, Cylinder):
        return zero, math.hypot(0.5 * shape.length(), shape.radius()), shape.radius()
    if isinstance(shape, Convex | Mesh):
        return zero, None, 0.0  # rho from the hull's vertices
    raise CurvatureBoundError(
        f"no curvature bound for a {type(shape).__name__} on a moving body",
        label=what,
    )


def _scene_row(plant, item: SceneDistanceBarrier, kinks: str) -> float:
    what = item.label
    inspector = item.scene_graph.model_inspector()
    nv = plant.num_velocities()
    welded = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
    chains, radii = [], []
    for gid in (item.geometry_a, item.geometry_b):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if body is None or int(body.index()) in welded:
            continue  # a static side: its support does not change (V6)
        shape = inspector.GetShape(gid)
        X_BG = inspector.GetPoseInFrame(gid)
        center, rho, r_max = _geometry_terms(shape, kinks, what)
        if rho is None:
            hull = inspector.GetConvexHull(gid)
            V = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
            rho = float(np.linalg.norm(V, axis=1).max())
        chains.append(point_chain(plant, body, X_BG @ center, rho, what))
        radii.append(r_max)
    if not chains:
        return 0.0
    if len(chains) == 2:
        chains = list(relative_chains(*chains))  # V5
    M = pair_matrix(nv, *chains)  # the material witness points (V2, V5)
    for chain, r_max in zip(chains, radii, strict=True):
        if r_max:
            M += r_max * _spin_matrix(nv, chain)  # the sliding witness (V7-V8)
    return _largest_eigenvalue(M)  # |dphi/dp| = 1


def row_curvature_bounds(
    plant: MultibodyPlant,
    items: Sequence,
    *,
    given: Mapping | None = None,
    obstacle_region_m=None,
    kinks: str = "raise",
) -> np.ndarray:
    """lambda of every row (V1): the ``curvature_bound`` of the velocity filter.

    Args:
        plant: the filter's plant (finalized).
        items: the filter's barriers.
        given: optional ``{label or row index: lambda}``: rows whose bound you
            give (a user's row; 0 for no guarantee between samples).
        obstacle_region_m: ``(center_m, radius_m)``, a ball that holds every
            moving obstacle's centre at all times (needed for a moving shape
            whose gradient grows with distance, e.g. a ball).
        kinks: ``"raise"`` or ``"between"`` (:data:`KINKS`).

    Raises:
        CurvatureBoundError: a row with no computed bound (naming it and the
            options that resolve it).
        ConfigurationError: a bad ``given``, ``obstacle_region_m`` or
            ``kinks``.
    """
    if kinks not in KINKS:
        raise ConfigurationError(f"kinks={kinks!r} must be one of {KINKS}")
    if obstacle_region_m is not None:
        obstacle_region_m = _region(obstacle_region_m)
    given = dict(given or {})
    labels = [getattr(item, "label", None) for item in items]
    unknown = [k for k in given if k not in labels and k not in range(len(items))]
    if unknown:
        raise ConfigurationError(
            f"given has {unknown!r}, which name no row: the keys are row labels "
            f"({[x for x in labels if x is not None]}) or indices (0 to "
            f"{len(items) - 1})"
        )
    out = np.zeros(len(items))
    for i, item in enumerate(items):
        label = getattr(item, "label", None)
        try:
            out[i] = _row(plant, item, i, label, given, obstacle_region_m, kinks)
        except CurvatureBoundError as e:
            raise e.At(i, label or type(item).__name__) from None
    return out


def _region(obstacle_region_m) -> tuple[np.ndarray, float]:
    """``(center_m, radius_m)`` checked: 3 finite numbers and one >= 0."""
    try:
        c, r = obstacle_region_m
        c, r = np.asarray(c, dtype=float), float(r)
    except (TypeError, ValueError):
        c, r = None, math.nan
    if c is None or c.shape != (3,) or not np.all(np.isfinite(c)) or not r >= 0:
        raise ConfigurationError(
            f"obstacle_region_m={obstacle_region_m!r} must be (center_m, radius_m): "
            "3 finite numbers and a radius >= 0 (m)"
        )
    return c, r


def _nonnegative(value, what: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if not (math.isfinite(x) and x >= 0):
        raise ConfigurationError(f"{what}={value!r} must be a finite number >= 0")
    return x


def _row(plant, item, i, label, given, obstacle_region_m, kinks) -> float:
    """lambda of one row (:func:`row_curvature_bounds`)."""
    if i in given or label in given:
        value = given[i] if i in given else given[label]
        return _nonnegative(value, f"given[{label or i!r}]")
    if isinstance(item, JointLimitBarrier):
        return 0.0  # linear in q
    if isinstance(item, PointBarrier):
        return _point_row(plant, item, obstacle_region_m)
    if isinstance(item, SelfCollisionBarrier):
        return _self_collision_row(plant, item)
    if isinstance(item, SceneDistanceBarrier):
        return _scene_row(plant, item, kinks)
    if callable(getattr(item, "curvature_bound", None)):
        name = f"{type(item).__name__}.curvature_bound(plant)"
        return _nonnegative(item.curvature_bound(plant), name)
    raise CurvatureBoundError(
        f"no computed curvature bound for a {type(item).__name__} row",
        (f"a method {type(item).__name__}.curvature_bound(plant) -> lambda",),
    )


__all__ = [
    "GIVE",
    "KINKS",
    "Chain",
    "CurvatureBoundError",
    "control_point_chain",
    "gradient_bound",
    "pair_matrix",
    "point_chain",
    "point_curvature_bound",
    "relative_chains",
    "row_curvature_bounds",
]
