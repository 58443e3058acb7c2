r"""The Lipschitz bound of every family of rows in q: the servo's tracking margin.

A position-servoed arm is at q, its set point at q_d, and the filter
certifies q_d. Each row's h then holds at the arm too if (``docs/velocity.md``,
"Safe where the arm is"; equation numbers S1-S4 are that section's)

.. math:: |h(q) - h(q_d)| \le \sum_j c_j |q_j - q_{d,j}|
          \quad\text{for every } q, q_d                          (S1)

:func:`row_lipschitz_bounds` gives the coefficients ``c`` (one per joint) of
every row from the plant and the row, with the chain machinery of
``curvature.py``: a point moves by ``|dp| <= sum_j L_j |dq_j|`` (S2), L_j the
bound on the distance from joint j's axis to the point over every q
(``Chain.lengths_m``), along the straight segment from q_d to q.

- a point row h(p(q)): ``c_j = G L_j``, G = max |dh/dp| over the ball the point
  can reach (``gradient_bound``, the curvature bound's V4);
- a self-collision pair, h = |d|^2 - r^2: ``c_j = 2 |d|_max (L_j^a + L_j^b)``
  over the two chains without their common joints (V5);
- a SceneGraph distance: ``|d phi| <=`` the largest displacement of a point
  of either geometry (the signed distance is 1-Lipschitz in each set's
  Hausdorff distance): ``c_j = L_j^a + L_j^b``, each L_j with the geometry's
  radius around its chain point (as V6);
- a joint limit, h = sigma (q_j - limit): ``c = e_j``.

A row of another kind gives its own through ``lipschitz_bound(plant)`` (n
numbers), or the caller gives it (``given``).
"""

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.curvature import (
    Chain,
    _geometry_terms,
    _largest_eigenvalue,
    _pair_distance_bound,
    _region,
    control_point_chain,
    gradient_bound,
    pair_matrix,
    point_chain,
    relative_chains,
)
from ptsf_drake.barriers.joint_limit import JointLimitBarrier
from ptsf_drake.barriers.moving import MovingBarrier
from ptsf_drake.barriers.plane import PlaneBarrier
from ptsf_drake.barriers.point import PointBarrier
from ptsf_drake.barriers.scene_distance import SceneDistanceBarrier
from ptsf_drake.barriers.self_collision import SelfCollisionBarrier
from ptsf_drake.barriers.smooth import BoxBarrier
from ptsf_drake.barriers.sphere import SphereBarrier
from ptsf_drake.errors import ConfigurationError

GIVE = "lipschitz_bound={label: c}"
"""How a caller of :func:`row_lipschitz_bounds` gives a row's bound itself."""


class LipschitzBoundError(ConfigurationError):
    """A row whose Lipschitz bound in q cannot be computed (naming the row
    and how to give it)."""


def _lengths(nv: int, chain: Chain) -> np.ndarray:
    """L_j per joint velocity (0 for a joint that does not move the point)."""
    out = np.zeros(nv)
    out[list(chain.velocities)] = chain.lengths_m
    return out


def _point_row(plant, item: PointBarrier, obstacle_region_m) -> np.ndarray:
    nv = plant.num_velocities()
    chain = control_point_chain(plant, item.point, item.label)
    if not chain.joints:
        return np.zeros(nv)
    shape, o, r = item.barrier, chain.base_m, chain.reach_m
    if isinstance(shape, MovingBarrier):
        shape = shape.shape
        if not isinstance(shape, PlaneBarrier):
            if obstacle_region_m is None:
                raise LipschitzBoundError(
                    f"{item.label}: a moving obstacle's |dh/dp| grows with "
                    "|p - c| and no region holds its centre; give "
                    "obstacle_region_m=(center_m, radius_m) or "
                    f"{GIVE}"
                )
            c, rc = _region(obstacle_region_m)
            o, r = o - c, r + rc
    return gradient_bound(shape, o, r, item.label) * _lengths(nv, chain)  # S2


def _self_collision_row(plant, item: SelfCollisionBarrier) -> np.ndarray:
    nv = plant.num_velocities()
    a = control_point_chain(plant, item.point_a, item.label)
    b = control_point_chain(plant, item.point_b, item.label)
    ta, tb = relative_chains(a, b)
    return 2.0 * _pair_distance_bound(a, b) * (_lengths(nv, ta) + _lengths(nv, tb))


def _scene_row(plant, item: SceneDistanceBarrier) -> np.ndarray:
    nv = plant.num_velocities()
    inspector = item.scene_graph.model_inspector()
    welded = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
    chains = []
    for gid in (item.geometry_a, item.geometry_b):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if body is None or int(body.index()) in welded:
            continue  # a static side does not move
        center, rho, _ = _geometry_terms(inspector.GetShape(gid), "between", "")
        if rho is None:
            hull = inspector.GetConvexHull(gid)
            V = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
            rho = float(np.linalg.norm(V, axis=1).max())
        X_BG = inspector.GetPoseInFrame(gid)
        chains.append(point_chain(plant, body, X_BG @ center, rho, item.label))
    if len(chains) == 2:
        chains = list(relative_chains(*chains))
    return sum((_lengths(nv, c) for c in chains), np.zeros(nv))


def _row(plant, item, nv, obstacle_region_m) -> np.ndarray:
    if isinstance(item, JointLimitBarrier):
        c = np.zeros(nv)
        c[item.resolve(plant)] = 1.0
        return c
    if isinstance(item, PointBarrier):
        return _point_row(plant, item, obstacle_region_m)
    if isinstance(item, SelfCollisionBarrier):
        return _self_collision_row(plant, item)
    if isinstance(item, SceneDistanceBarrier):
        return _scene_row(plant, item)
    own = getattr(item, "lipschitz_bound", None)
    if callable(own):
        return _check(own(plant), nv, f"{type(item).__name__}.lipschitz_bound(plant)")
    raise LipschitzBoundError(
        f"no computed Lipschitz bound for a {type(item).__name__} row; give "
        f"a method {type(item).__name__}.lipschitz_bound(plant) -> c (one "
        f"number >= 0 per joint), or {GIVE}"
    )


def _check(value, nv: int, what: str) -> np.ndarray:
    try:
        c = np.broadcast_to(np.asarray(value, dtype=float), (nv,)).copy()
    except (TypeError, ValueError):
        c = np.full(nv, math.nan)
    if not (np.all(np.isfinite(c)) and np.all(c >= 0)):
        raise ConfigurationError(
            f"{what}={value!r} must be one finite number >= 0 or {nv} of them "
            "(one per joint)"
        )
    return c


def _check_given(items, given) -> dict:
    given = dict(given or {})
    labels = [getattr(item, "label", None) for item in items]
    unknown = [k for k in given if k not in labels and k not in range(len(items))]
    if unknown:
        raise ConfigurationError(
            f"lipschitz_bound has {unknown!r}, which name no row: the keys are "
            f"row labels ({[x for x in labels if x is not None]}) or indices "
            f"(0 to {len(items) - 1})"
        )
    return given


def row_lipschitz_bounds(
    plant: MultibodyPlant,
    items: Sequence,
    *,
    given: Mapping | None = None,
    obstacle_region_m=None,
) -> np.ndarray:
    """c of every row (S1): an (m, n) array, ``|h_i(q) - h_i(q')| <= c_i .
    |q - q'|`` (per joint, absolute values) for every q, q'.

    Args:
        plant: the filter's plant (finalized).
        items: the filter's barriers.
        given: optional ``{label or row index: c}`` (one number or one per
            joint): rows whose bound you give.
        obstacle_region_m: ``(center_m, radius_m)``, a ball that holds every
            moving obstacle's centre (a moving shape other than a plane).

    Raises:
        LipschitzBoundError: a row with no computed bound (naming it).
    """
    nv = plant.num_velocities()
    given = _check_given(items, given)
    labels = [getattr(item, "label", None) for item in items]
    out = np.zeros((len(items), nv))
    for i, (item, label) in enumerate(zip(items, labels, strict=True)):
        if i in given or label in given:
            value = given[i] if i in given else given[label]
            out[i] = _check(value, nv, f"lipschitz_bound[{label or i!r}]")
        else:
            try:
                out[i] = _row(plant, item, nv, obstacle_region_m)
            except LipschitzBoundError as e:
                raise LipschitzBoundError(f"row {i} ({label}): {e}") from None
    return out


def _is_ball(shape) -> bool:
    """A SphereBarrier's h (a subclass that keeps it counts)."""
    return all(
        getattr(type(shape), m) is getattr(SphereBarrier, m)
        for m in ("value", "gradient", "hessian")
    )


def _ball_margin(radius_m: float, rho_m: float) -> float:
    """S3: h = |d|^2 - r^2 with |d(q) - d(q_d)| <= rho: h(q) < 0 gives
    |d(q_d)| < r + rho, so h(q_d) >= 2 r rho + rho^2 keeps h(q) >= 0."""
    return 2.0 * radius_m * rho_m + rho_m * rho_m


def _is_box(shape) -> bool:
    return all(
        getattr(type(shape), m) is getattr(BoxBarrier, m)
        for m in ("value", "gradient", "hessian")
    )


def _box_margin(shape: BoxBarrier, rho_m: float) -> float:
    """S3 for a box row: h(q) < 0 puts p(q) within R = sqrt(r^2 + delta^2)
    of the box, so the path to p(q_d) stays within R + rho of it, where
    ``|dh/dp| <= 2 (R + rho) + sqrt(3) delta / 2`` (smooth.py's spline)."""
    R = math.hypot(shape.clearance_m, shape.smoothing_m)
    G = 2.0 * (R + rho_m) + math.sqrt(3.0) * shape.smoothing_m / 2.0
    return G * rho_m


def row_tracking_margins(
    plant: MultibodyPlant,
    items: Sequence,
    tracking_error_rad,
    *,
    given: Mapping | None = None,
    obstacle_region_m=None,
) -> np.ndarray:
    """delta_i of every row (S3): ``h_i(q_d) >= delta_i`` and ``|q_j - q_d,j|
    <= e_bar_j`` give ``h_i(q) >= 0``.

    A ball row (a ``SphereBarrier`` on a point, moving or not; a
    self-collision pair), ``h = |d|^2 - r^2``: ``2 r rho + rho^2`` with rho =
    ``L . e_bar`` the point's (or the pair's) displacement bound (S2); a
    box row (``BoxBarrier``), ``(2 (R + rho) + sqrt(3) delta / 2) rho`` with R
    = ``sqrt(r^2 + delta^2)`` (its zero set's farthest distance); any
    other row: ``c_i . e_bar`` (S1, :func:`row_lipschitz_bounds`; ``given``
    and ``obstacle_region_m`` as there).
    """
    nv = plant.num_velocities()
    e_bar = np.broadcast_to(np.asarray(tracking_error_rad, dtype=float), (nv,))
    given = _check_given(items, given)
    out = np.empty(len(items))
    for i, item in enumerate(items):
        label = getattr(item, "label", None)
        if i not in given and label not in given:
            if isinstance(item, PointBarrier):
                shape = item.barrier
                if isinstance(shape, MovingBarrier):
                    shape = shape.shape
                if _is_ball(shape) or _is_box(shape):
                    chain = control_point_chain(plant, item.point, label)
                    rho = float(_lengths(nv, chain) @ e_bar)
                    out[i] = (
                        _ball_margin(shape.radius_m, rho)
                        if _is_ball(shape)
                        else _box_margin(shape, rho)
                    )
                    continue
            if isinstance(item, SelfCollisionBarrier):
                a = control_point_chain(plant, item.point_a, label)
                b = control_point_chain(plant, item.point_b, label)
                ta, tb = relative_chains(a, b)
                rho = float((_lengths(nv, ta) + _lengths(nv, tb)) @ e_bar)
                out[i] = _ball_margin(item.radius_m, rho)
                continue
        try:
            c = row_lipschitz_bounds(
                plant,
                [item],
                given=_one(given, i, label),
                obstacle_region_m=obstacle_region_m,
            )[0]
        except LipschitzBoundError as e:
            message = str(e).removeprefix(f"row 0 ({label}): ")
            raise LipschitzBoundError(f"row {i} ({label}): {message}") from None
        out[i] = c @ e_bar
    return out


def _is_plane(shape) -> bool:
    return all(
        getattr(type(shape), m) is getattr(PlaneBarrier, m)
        for m in ("value", "gradient", "hessian")
    )


@dataclass(frozen=True)
class HessianTerms:
    """Each row's second-order terms near q_d (S7). Along a straight line
    q(s) = q_d + s w whose points stay within ``rho`` of q_d's,

        phi''(s) = p'' H_p p'' + dh/dp . p''[w, w],
        |d^2 q h|_jk <= hessian_p L_j L_k + G D_jk,   -phi'' <= G |w|' D |w|,

    with L_j the chain lengths (S2: |dp/dq_j| <= L_j), D the points'
    acceleration matrix (V2, V5: |d2p/dq_j dq_k| <= D_jk), ``hessian_p`` a
    bound on |H_p| (2 for a ball, a box, a pair; 0 for a plane) and G a bound
    on |dh/dp| there: ``min(2 (sqrt(h + offset) + rho) + extra,
    gradient_max)``, or the constant ``gradient`` where it is finite (a
    plane). ``local`` False: no terms (the row keeps the global margin)."""

    local: np.ndarray  # (m,) bool
    D: np.ndarray  # (m, n, n)
    lengths: np.ndarray  # (m, n)
    hessian_p: np.ndarray  # (m,)
    offset: np.ndarray  # (m,) |d|^2 <= h + offset
    extra: np.ndarray  # (m,) |dh/dp| <= 2 |d| + extra
    gradient: np.ndarray  # (m,) a constant |dh/dp| bound, or NaN
    gradient_max: np.ndarray  # (m,) |dh/dp| over every reachable point (V4)

    def gradient_near(self, h, rho) -> np.ndarray:
        """G per row at h(q_d), its points within rho of q_d's."""
        d = np.sqrt(np.maximum(h + self.offset, 0.0))
        G = np.minimum(2.0 * (d + rho) + self.extra, self.gradient_max)
        return np.where(np.isnan(self.gradient), G, self.gradient)


def row_hessian_terms(plant: MultibodyPlant, items: Sequence) -> HessianTerms:
    """:class:`HessianTerms` of every row (S7):

    - a static point row on a plane, h = n . p - o: H_p = 0, G = |n|;
    - a static ball row, h = |p - c|^2 - r^2: H_p = 2 I, |dh/dp| = 2 |d| with
      |d|^2 = h + r^2;
    - a static box row: H_p = R diag(psi''(s_k)) R' with psi'' in [0, 2]
      (``smooth_square``), |dh/dp| <= 2 |d| + sqrt(3) delta / 2 with |d|^2 <=
      h + r^2 + delta^2 (|d| the distance to the box; |psi'| <= 2 sqrt(psi),
      so sqrt(h + r^2 + delta^2) is 1-Lipschitz in p);
    - a self-collision pair, h = |d|^2 - r^2, d = p_a - p_b: as the ball's,
      with the pair's chains without their common joints;
    - a joint limit (linear): 0.

    Moving obstacles (b also moves with t), SceneGraph distances (their
    Hessian grows as 1/distance) and other rows: not local.
    """
    nv, m = plant.num_velocities(), len(items)
    local = np.zeros(m, bool)
    D, lengths = np.zeros((m, nv, nv)), np.zeros((m, nv))
    hessian_p, offset, extra = np.zeros(m), np.zeros(m), np.zeros(m)
    gradient, gradient_max = np.full(m, math.nan), np.full(m, math.inf)
    for i, item in enumerate(items):
        if isinstance(item, JointLimitBarrier):
            local[i], gradient[i] = True, 0.0
        elif isinstance(item, PointBarrier):
            shape = item.barrier
            if not (_is_ball(shape) or _is_box(shape) or _is_plane(shape)):
                continue
            local[i] = True
            chain = control_point_chain(plant, item.point, item.label)
            if not chain.joints:
                gradient[i] = 0.0
                continue
            lengths[i] = _lengths(nv, chain)
            D[i] = pair_matrix(nv, chain)  # V2
            gradient_max[i] = gradient_bound(
                shape, chain.base_m, chain.reach_m, item.label
            )  # V4
            if _is_plane(shape):
                gradient[i] = float(np.linalg.norm(shape.normal))
                continue
            hessian_p[i] = 2.0
            if _is_ball(shape):
                offset[i] = shape.radius_m**2
            else:
                offset[i] = shape.clearance_m**2 + shape.smoothing_m**2
                extra[i] = math.sqrt(3.0) * shape.smoothing_m / 2.0
        elif isinstance(item, SelfCollisionBarrier):
            a = control_point_chain(plant, item.point_a, item.label)
            b = control_point_chain(plant, item.point_b, item.label)
            ta, tb = relative_chains(a, b)
            local[i] = True
            lengths[i] = _lengths(nv, ta) + _lengths(nv, tb)
            D[i] = pair_matrix(nv, ta, tb)  # V5
            hessian_p[i] = 2.0
            offset[i] = item.radius_m**2
            gradient_max[i] = 2.0 * _pair_distance_bound(a, b)
    return HessianTerms(
        local, D, lengths, hessian_p, offset, extra, gradient, gradient_max
    )


def row_hessian_bounds(plant: MultibodyPlant, items: Sequence) -> np.ndarray:
    """Lambda_i >= |d^2 h_i / ds^2| / |v|^2 of every row over every q (the
    largest eigenvalue of S7's elementwise bound, with the reachable ball's
    gradient bound); NaN for a row without one."""
    t = row_hessian_terms(plant, items)
    G = np.where(np.isnan(t.gradient), t.gradient_max, t.gradient)
    out = np.full(len(items), math.nan)
    for i in np.flatnonzero(t.local):
        L = t.lengths[i]
        M = t.hessian_p[i] * np.outer(L, L) + G[i] * t.D[i]
        out[i] = _largest_eigenvalue(M) if M.any() else 0.0
    return out


def _one(given: dict, i: int, label) -> dict:
    """``given``'s entry for row i, keyed 0 (a one-row call)."""
    if i in given:
        return {0: given[i]}
    if label in given:
        return {0: given[label]}
    return {}


__all__ = [
    "GIVE",
    "HessianTerms",
    "LipschitzBoundError",
    "row_hessian_bounds",
    "row_hessian_terms",
    "row_lipschitz_bounds",
    "row_tracking_margins",
]
