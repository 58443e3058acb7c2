"""Barriers read from a Drake scene: SceneGraph's collision geometry as obstacles
and control points.

:func:`scene_barriers` turns the proximity (collision) geometry of a
``MultibodyPlant`` and its ``SceneGraph`` into the rows of a
:class:`~ptsf_drake.safety_filter.SafetyFilter`:

- every collision geometry **outside** the robot is an obstacle, at its pose
  in the plant's default context (it must be on the world or on a body welded
  to it);
- every collision **sphere** on the robot is a control point (the sphere's
  centre on its body), and each obstacle is grown by the sphere's radius
  (:func:`~ptsf_drake.barriers.inflated`), so keeping the centre out keeps the
  whole sphere out;
- a robot **capsule** or **cylinder** is replaced by a chain of spheres on its
  axis that contains it (:func:`sphere_cover`, with its reach beyond the
  shape);
- a pair the scene's collision filters exclude (``CollisionFiltered``) gets
  no row;
- with ``self_collision=True``, every pair of robot spheres on two different
  bodies gets a :class:`~ptsf_drake.barriers.SelfCollisionBarrier` row,
  except the pairs the collision filters exclude (MultibodyPlant excludes
  the bodies a joint connects) and those the user excludes.

With ``distance_queries=True`` the rows are instead SceneGraph's own signed
distance between each obstacle and each robot collision geometry, any
convex shape or mesh (``barriers/scene_distance.py``): relative degree 1,
for the :class:`~ptsf_drake.velocity_filter.VelocitySafetyFilter` only.

One row per (obstacle, robot sphere), labelled
``"<obstacle geometry>@<robot geometry>"`` (``#k`` for the k-th sphere of a
chain), then one per self-collision pair, ``"<robot geometry>|<robot
geometry>"``.
"""

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    Convex,
    Cylinder,
    GeometryId,
    HalfSpace,
    Mesh,
    Role,
    SceneGraph,
    SceneGraphInspector,
    Shape,
    Sphere,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import FrameIndex, ModelInstanceIndex

from ptsf_drake.barriers import (
    Barrier,
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    PlaneBarrier,
    PointBarrier,
    SelfCollisionBarrier,
    SphereBarrier,
    inflated,
)
from ptsf_drake.barriers.polytope import ConvexPolytope, PolytopeBarrier
from ptsf_drake.barriers.scene_distance import (
    SceneDistanceBarrier,
    SceneQueries,
    pair_distance,
)
from ptsf_drake.checks import as_nonnegative
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint

_FIX_ROBOT = (
    "add collision spheres (or capsules, cylinders) to the robot's model, or "
    "pass control_points=[(ControlPoint(frame=..., p_BQ_m=...), radius_m), ...]"
)


@dataclass(frozen=True)
class SphereCover:
    """Balls of one radius, centred on a shape's axis, whose union contains it.

    Attributes:
        centers_G: (n, 3) ball centres in the shape's frame G (on its z axis).
        radius_m: the balls' common radius R'.
        reach_m: how far the union reaches beyond the shape: every point of
            the union is within ``reach_m`` of the shape, and some point is
            exactly that far (the bound is tight).
    """

    centers_G: np.ndarray
    radius_m: float
    reach_m: float


def sphere_cover(shape: Capsule | Cylinder, *, tolerance_m: float = 0.01):
    r"""The chain of balls that stands for a capsule or cylinder of the robot.

    **Capsule** (radius R, length L between the caps' centres): n >= 2 balls
    of radius ``R' = sqrt(R^2 + s^2/4)`` at spacing ``s = L/(n-1)`` from one
    cap centre to the other. A point of the capsule is within s/2 (axially)
    and R (radially) of a centre, so the union contains the capsule; every
    point of the union is within R' of the axis segment, so

    .. math:: \text{reach} = R' - R \le \text{tolerance\_m},

    with n the smallest for which this holds:
    ``n = 1 + ceil(L / (2 sqrt(2 R tol + tol^2)))``.

    **Cylinder** (radius R, length L, flat ends): n >= 1 balls of radius
    ``R' = sqrt(R^2 + s^2/4)`` at the centres of n equal slices (``s =
    L/n``). The union contains the cylinder; a point of a ball cannot stick
    out both radially and past an end face (that would put it farther than
    R' from the centre), so

    .. math:: \text{reach} = R' - \min(R, s/2).

    Balls on the axis cannot follow a flat end: this reach is smallest,
    ``(sqrt 2 - 1) R = 0.41 R``, at ``s = 2R``, at most ``0.57 R`` for any
    ``L >= 2R``, and tends to R for a flat disc. n is the integer next to
    ``L / 2R`` with the smaller reach (``tolerance_m`` is not used).

    Args:
        shape: a ``pydrake.geometry.Capsule`` or ``Cylinder`` (axis: z of its
            frame G, centred at G's origin).
        tolerance_m: the largest reach allowed for a capsule (> 0).
    """
    R, L = float(shape.radius()), float(shape.length())
    if isinstance(shape, Capsule):
        tol = as_nonnegative(tolerance_m, "tolerance_m")
        if tol <= 0:
            raise ConfigurationError(f"tolerance_m={tolerance_m!r} must be > 0")
        half_spacing = math.sqrt(2.0 * R * tol + tol * tol)
        n = 1 + max(1, math.ceil(L / (2.0 * half_spacing) - 1e-12))
        z = np.linspace(-0.5 * L, 0.5 * L, n)
        radius = math.hypot(R, 0.5 * L / (n - 1))
        reach = radius - R
    elif isinstance(shape, Cylinder):

        def reach_of(n):
            half = 0.5 * L / n
            return math.hypot(R, half) - min(R, half)

        x = L / (2.0 * R)
        n = min({max(1, math.floor(x)), max(1, math.ceil(x))}, key=reach_of)
        s = L / n
        z = -0.5 * L + s * (np.arange(n) + 0.5)
        radius = math.hypot(R, 0.5 * s)
        reach = reach_of(n)
    else:
        raise ConfigurationError(
            f"shape={shape!r} must be a Capsule or a Cylinder to be covered by spheres"
        )
    centers = np.zeros((len(z), 3))
    centers[:, 2] = z
    return SphereCover(centers_G=centers, radius_m=radius, reach_m=reach)


@dataclass(frozen=True)
class _RobotSphere:
    point: ControlPoint
    radius_m: float
    name: str  # the row label's right-hand side
    geometries: tuple  # robot GeometryIds it stands for (for the filters)
    body: int  # the index of its body


def _describe(inspector: SceneGraphInspector, gid: GeometryId) -> str:
    kind = type(inspector.GetShape(gid)).__name__
    frame = inspector.GetName(inspector.GetFrameId(gid))
    return f"geometry {inspector.GetName(gid)!r} ({kind}) on frame {frame!r}"


def _labels(inspector: SceneGraphInspector, ids) -> dict:
    """A name per geometry: its own, or ``"<frame>/<name>"`` where several
    geometries share a name (names are unique only within a frame)."""
    names = [inspector.GetName(g) for g in ids]
    out = {}
    for gid, name in zip(ids, names, strict=True):
        if names.count(name) > 1:
            frame = inspector.GetName(inspector.GetFrameId(gid))
            name = f"{frame}/{name.rsplit('::', 1)[-1]}"
        out[gid] = name
    return out


def _obstacle_barrier(
    shape: Shape,
    X_WG: RigidTransform,
    name: str,
    smoothing_m: float,
    inspector: SceneGraphInspector,
    gid: GeometryId,
) -> Barrier | None:
    """The barrier of one obstacle in the world, or None if the shape has none."""
    if isinstance(shape, Convex | Mesh):
        # The exact distance to its convex hull (barriers/polytope.py).
        polytope = ConvexPolytope.FromShape(shape, X_WG, inspector.GetConvexHull(gid))
        return PolytopeBarrier(polytope, name=name)
    p_WG = X_WG.translation()
    R_WG = X_WG.rotation().matrix()
    if isinstance(shape, Sphere):
        return SphereBarrier(center_m=p_WG, radius_m=shape.radius(), name=name)
    if isinstance(shape, HalfSpace):
        # The boundary is G's z = 0 plane; the outward normal is +z of G.
        n = R_WG[:, 2]
        return PlaneBarrier(normal=n, offset_m=float(n @ p_WG), name=name)
    if isinstance(shape, Box):
        a = 0.5 * np.array([shape.width(), shape.depth(), shape.height()])
        return BoxBarrier(
            center_m=p_WG,
            half_extents_m=a,
            R_WB=R_WG,
            smoothing_m=min(smoothing_m, 0.5 * a.min()),
            name=name,
        )
    if isinstance(shape, Capsule | Cylinder):
        R, L = shape.radius(), shape.length()
        ends = (X_WG @ np.array([0.0, 0.0, -0.5 * L]), X_WG @ np.array([0, 0, 0.5 * L]))
        if isinstance(shape, Capsule):
            return CapsuleBarrier(
                start_m=ends[0],
                end_m=ends[1],
                radius_m=R,
                smoothing_m=min(smoothing_m, 0.5 * L),
                name=name,
            )
        return CylinderBarrier(
            start_m=ends[0],
            end_m=ends[1],
            radius_m=R,
            smoothing_m=min(smoothing_m, 0.5 * min(R, 0.5 * L)),
            name=name,
        )
    return None


def _bounding_box(
    inspector: SceneGraphInspector, gid, X_WG: RigidTransform, name, smoothing_m
) -> Barrier | None:
    """The obstacle's oriented bounding box as a barrier (it contains the shape)."""
    obb = inspector.GetObbInGeometryFrame(gid)
    if obb is None:
        return None
    X_WO = X_WG @ obb.pose()
    a = np.asarray(obb.half_width(), dtype=float)
    if a.min() <= 0:
        return None
    return BoxBarrier(
        center_m=X_WO.translation(),
        half_extents_m=a,
        R_WB=X_WO.rotation().matrix(),
        smoothing_m=min(smoothing_m, 0.5 * a.min()),
        name=name,
    )


def _instances(value, plant: MultibodyPlant, name: str) -> set:
    items = [value] if isinstance(value, ModelInstanceIndex) else list(value)
    out = set()
    for m in items:
        if not isinstance(m, ModelInstanceIndex) or not (
            0 <= int(m) < plant.num_model_instances()
        ):
            raise ConfigurationError(
                f"{name} holds {m!r}; it must hold ModelInstanceIndex values of "
                f"the plant (0 to {plant.num_model_instances() - 1})"
            )
        out.add(m)
    return out


def _unique_frame_name(plant: MultibodyPlant, name: str) -> str:
    owners = [
        plant.GetModelInstanceName(f.model_instance())
        for f in (plant.get_frame(FrameIndex(i)) for i in range(plant.num_frames()))
        if f.name() == name
    ]
    if len(owners) > 1:
        raise ConfigurationError(
            f"the frame name {name!r} is used in several model instances "
            f"({', '.join(owners)}); ControlPoint names frames by name alone, "
            "so the names must be unique in the plant"
        )
    return name


def scene_barriers(
    plant: MultibodyPlant,
    scene_graph: SceneGraph,
    *,
    robot_instances: ModelInstanceIndex | Sequence[ModelInstanceIndex],
    control_points: Sequence[tuple[ControlPoint, float]] | None = None,
    ignore_instances: Sequence[ModelInstanceIndex] = (),
    margin_m: float = 0.0,
    smoothing_m: float = 0.01,
    cover_tolerance_m: float = 0.01,
    bound_meshes: bool = False,
    skip_unsupported: bool = False,
    self_collision: bool = False,
    self_collision_exclude: Sequence[tuple] = (),
    distance_queries: bool = False,
    influence_distance_m: float = math.inf,
) -> list[PointBarrier | SelfCollisionBarrier | SceneDistanceBarrier]:
    """The filter's rows for every (obstacle, robot sphere) pair of a scene.

    Reads the model of ``scene_graph`` (``model_inspector()``): shapes, poses,
    names and collision filters as declared when the diagram was built.
    Collision filters set later on a context are not seen.

    **Obstacles**: every proximity geometry of a model instance neither in
    ``robot_instances`` nor in ``ignore_instances``, at its pose in
    ``plant.CreateDefaultContext()``. Sphere, Box (oriented), Capsule,
    Cylinder and HalfSpace are supported (as ``SphereBarrier``,
    ``BoxBarrier``, ``CapsuleBarrier``, ``CylinderBarrier`` and
    ``PlaneBarrier``; the half space's boundary is the z = 0 plane of its
    frame, its outside +z); a Convex or a Mesh as a ``PolytopeBarrier``, the
    exact signed distance to its convex hull (``barriers/polytope.py``).
    With ``bound_meshes=True``, an Ellipsoid is guarded by its oriented
    bounding box (``GetObbInGeometryFrame``), which contains it. The
    geometry must sit on the world or on a body welded to it; geometry on a
    moving body (a free body, another robot) is not supported: put its
    model instance in
    ``robot_instances`` or ``ignore_instances``.

    **Control points** (unless ``control_points`` is given): every sphere on
    a robot body is one, with its radius; a capsule or cylinder becomes the
    chain of :func:`sphere_cover` (``cover_tolerance_m``). Robot bodies welded
    to the world are skipped (their points cannot move), and the robot's own
    geometry is never an obstacle (see self_collision below). Other robot shapes
    (Mesh, Convex, Box, ...) raise :class:`ConfigurationError`: add spheres to
    the model, or pass ``control_points``.

    **Explicit** ``control_points=[(ControlPoint, radius_m), ...]`` replace the
    robot's geometry as control points. Such a point is guarded against
    every obstacle except those the collision filters exclude from all the
    proximity geometry of its body.

    **Self-collision** (``self_collision=True``): a row for every pair of
    control points on two different robot bodies, keeping their spheres
    apart (radius: the sum of the two, plus ``margin_m``). No row for a pair
    the collision filters exclude (MultibodyPlant excludes the bodies a joint
    connects; for explicit points: every pair of their bodies' geometries
    excluded, or, where a body has no geometry, a joint between the two
    bodies), nor for a pair of bodies in ``self_collision_exclude``. Two
    spheres near one joint of links two apart (across a short link) may
    overlap in every pose: exclude those bodies.

    Args:
        plant: a finalized plant registered with ``scene_graph``.
        scene_graph: the plant's SceneGraph.
        robot_instances: the model instance(s) of the robot the filter acts on.
        control_points: optional explicit (point, radius in metres) pairs.
        ignore_instances: model instances that are neither robot nor obstacle.
        margin_m: extra clearance added to every row's radius.
        smoothing_m: the smoothing of box, capsule and cylinder barriers,
            reduced where a shape is thinner (half its smallest half-extent,
            half its length, ...).
        cover_tolerance_m: the reach allowed for a robot capsule's chain.
        bound_meshes: guard Ellipsoid obstacles by their oriented bounding
            boxes (otherwise they are unsupported).
        skip_unsupported: skip unsupported geometry (with one
            ``UserWarning`` naming each skipped geometry, its frame and why)
            instead of raising :class:`ConfigurationError`.
        self_collision: also add the self-collision rows (above).
        self_collision_exclude: pairs ``(body_a, body_b)`` of robot bodies
            (names, or ``RigidBody`` s) whose spheres get no self-collision
            row.
        distance_queries: rows from SceneGraph's signed distance between
            the robot's own collision geometry and each obstacle
            (:class:`~ptsf_drake.barriers.scene_distance.SceneDistanceBarrier`,
            for the velocity filter only; below).
        influence_distance_m: the broadphase of those SceneGraph rows
            (``SceneDistanceBarrier.influence_distance_m``: a row whose
            certified lower bound of h exceeds it is not measured); default
            inf, every row every tick. Only with ``distance_queries``.

    **With** ``distance_queries=True`` (relative degree 1: the
    :class:`~ptsf_drake.velocity_filter.VelocitySafetyFilter`; the torque
    filter refuses these rows): one row per (obstacle geometry, robot
    geometry) pair, ``h = phi - margin_m``, with phi SceneGraph's signed
    distance of the two shapes themselves (no sphere cover, no smoothing, no
    inflation). Every shape SceneGraph measures is supported: obstacles
    Box, Capsule, Convex, Cylinder, Ellipsoid, Mesh (as its convex hull) and
    Sphere, and any of these on the robot's moving bodies; a HalfSpace only
    against a robot Sphere (SceneGraph's table), other pairs are
    unsupported (``skip_unsupported``). For accuracy: a robot Sphere against
    a Convex or Mesh obstacle is the exact row instead (a ``PointBarrier``
    on the sphere's centre with a ``PolytopeBarrier``, not SceneGraph's
    iterative pair query); a pair of polytopes (Box, Convex or Mesh on both
    sides) is unsupported (the closest features switch within a period by
    more than the margin covers; cover the robot by spheres); a robot
    Capsule against a Convex or Mesh obstacle is its :func:`sphere_cover`
    (``cover_tolerance_m``), each ball an exact row labelled ``#k``; a
    Capsule against a Capsule, or a Sphere or Capsule against a robot Convex
    or Mesh, warns (SceneGraph overestimates those distances). With
    ``self_collision``, one row per pair of robot geometries on two moving
    bodies, the collision filters and ``self_collision_exclude`` applied as
    above. ``control_points``, ``smoothing_m`` and ``bound_meshes`` do not
    apply
    (explicit points are refused). Labels: ``"<obstacle>@<robot
    geometry>"`` and ``"<robot geometry a>|<robot geometry b>"``. The filter
    must be built on this ``plant`` (the rows query this ``scene_graph``,
    ``barriers/scene_distance.py``).

    Returns:
        One :class:`PointBarrier` per guarded pair, obstacle-major, labelled
        ``"<obstacle>@<robot geometry>"`` (``#k`` for the k-th sphere of a
        chain; ``"<obstacle>@<frame>"`` for explicit points, with ``#k`` when
        a frame holds several); then, with ``self_collision``, one
        :class:`~ptsf_drake.barriers.SelfCollisionBarrier` per pair, labelled
        ``"<robot geometry a>|<robot geometry b>"``, in the order of the
        robot's spheres.

    Raises:
        ConfigurationError: an unsupported geometry (naming it and its
            frame) while ``skip_unsupported`` is False, bad arguments, or a
            scene with no row (no obstacle and no self-collision pair) or no
            control point.
    """
    if not plant.is_finalized():
        raise ConfigurationError("the plant must be finalized")
    inspector = scene_graph.model_inspector()
    if not (
        plant.geometry_source_is_registered()
        and inspector.SourceIsRegistered(plant.get_source_id())
    ):
        raise ConfigurationError(
            "the plant is not registered with this scene_graph (build them with "
            "AddMultibodyPlantSceneGraph)"
        )
    robot = _instances(robot_instances, plant, "robot_instances")
    if not robot:
        raise ConfigurationError("robot_instances must name at least one instance")
    ignored = _instances(ignore_instances, plant, "ignore_instances")
    margin = as_nonnegative(margin_m, "margin_m")
    smoothing = as_nonnegative(smoothing_m, "smoothing_m")
    if smoothing <= 0:
        raise ConfigurationError(f"smoothing_m={smoothing_m!r} must be > 0")
    if not isinstance(self_collision, bool):
        raise ConfigurationError(
            f"self_collision={self_collision!r} must be True or False"
        )
    exclude = _excluded_body_pairs(plant, robot, self_collision_exclude)
    if exclude and not self_collision:
        raise ConfigurationError(
            "self_collision_exclude is given but self_collision is False; pass "
            "self_collision=True"
        )
    if not isinstance(distance_queries, bool):
        raise ConfigurationError(
            f"distance_queries={distance_queries!r} must be True or False"
        )
    if influence_distance_m != math.inf and not distance_queries:
        raise ConfigurationError(
            f"influence_distance_m={influence_distance_m!r} is for the SceneGraph "
            "rows of distance_queries=True; pass distance_queries=True"
        )
    if distance_queries and control_points is not None:
        raise ConfigurationError(
            "control_points with distance_queries=True: the distance rows are "
            "the robot's own collision geometry; pass one or the other"
        )

    context = plant.CreateDefaultContext()
    world_id = inspector.world_frame_id()
    welded = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
    skipped: list[str] = []

    def unsupported(gid, why):
        message = f"{_describe(inspector, gid)}: {why}"
        if not skip_unsupported:
            raise ConfigurationError(message)
        skipped.append(message)

    obstacles: list[tuple[GeometryId, Barrier]] = []
    robot_geometry: list[tuple[GeometryId, object]] = []  # (id, body)
    all_ids = sorted(
        inspector.GetAllGeometryIds(Role.kProximity), key=lambda g: g.get_value()
    )
    label = _labels(inspector, all_ids)
    for gid in all_ids:
        frame_id = inspector.GetFrameId(gid)
        body = plant.GetBodyFromFrameId(frame_id)
        instance = body.model_instance() if body is not None else None
        if instance in ignored:
            continue
        if instance in robot:
            robot_geometry.append((gid, body))
            continue
        if inspector.IsDeformableGeometry(gid):
            unsupported(gid, "deformable geometry is not supported")
            continue
        X_FG = inspector.GetPoseInFrame(gid)
        if frame_id == world_id:
            X_WG = X_FG
        elif body is not None and int(body.index()) in welded:
            X_WG = body.EvalPoseInWorld(context) @ X_FG
        else:
            unsupported(
                gid,
                "it is on a moving frame; obstacles must be on the world or on "
                "a body welded to it (or pass its model instance in "
                "robot_instances or ignore_instances)",
            )
            continue
        name = label[gid]
        if distance_queries:
            obstacles.append((gid, name, X_WG))
            continue
        shape = inspector.GetShape(gid)
        barrier = _obstacle_barrier(shape, X_WG, name, smoothing, inspector, gid)
        if barrier is None and bound_meshes and not isinstance(shape, HalfSpace):
            barrier = _bounding_box(inspector, gid, X_WG, name, smoothing)
        if barrier is None:
            allowed = "Sphere, Box, Capsule, Cylinder, HalfSpace, Convex, Mesh"
            unsupported(
                gid,
                f"an obstacle must be one of {allowed}"
                + ("" if bound_meshes else " (or pass bound_meshes=True)"),
            )
            continue
        obstacles.append((gid, barrier))

    if distance_queries:
        rows = _distance_rows(
            plant,
            scene_graph,
            obstacles,
            robot_geometry,
            welded,
            label,
            margin,
            self_collision,
            exclude,
            unsupported,
            cover_tolerance_m,
            influence_distance_m,
        )
        if skipped:
            _warn_skipped(skipped)
        if not rows:
            raise ConfigurationError(
                "the scene has no distance row: no pair of a supported obstacle "
                "and a collision geometry on a moving body of robot_instances"
                + (" and no self-collision pair" if self_collision else "")
            )
        return rows
    if control_points is None:
        spheres = _robot_spheres(
            plant,
            inspector,
            robot_geometry,
            welded,
            label,
            cover_tolerance_m,
            unsupported,
        )
    else:
        spheres = _explicit_points(plant, control_points, robot_geometry)
    if skipped:
        _warn_skipped(skipped)
    if not spheres:
        raise ConfigurationError(
            f"the robot has no control point: no collision sphere, capsule or "
            f"cylinder on a moving body of robot_instances; {_FIX_ROBOT}"
        )
    pairs = (
        _self_collision_rows(plant, inspector, spheres, exclude, margin)
        if self_collision
        else []
    )
    if not obstacles and not pairs:
        raise ConfigurationError(
            "the scene has no supported obstacle (collision geometry outside "
            "robot_instances and ignore_instances)"
            + (" and no self-collision pair" if self_collision else "")
        )
    return [
        PointBarrier(
            barrier=inflated(barrier, s.radius_m + margin),
            point=s.point,
            name=f"{barrier.name}@{s.name}",
        )
        for gid, barrier in obstacles
        for s in spheres
        if not (
            s.geometries
            and all(inspector.CollisionFiltered(gid, g) for g in s.geometries)
        )
    ] + pairs


def _warn_skipped(skipped):
    count = f"{len(skipped)} geometr{'y' if len(skipped) == 1 else 'ies'}"
    warnings.warn(
        f"scene_barriers skipped {count}: " + "; ".join(skipped),
        UserWarning,
        stacklevel=3,
    )


def _exact_rows(plant, inspector, ga, gb, body, X_WO, name, margin, cover=None):
    """The exact rows of robot geometry ``ga`` (a Sphere, or the balls of a
    capsule's ``cover``, labelled ``#k``) against the polytope ``gb`` at
    ``X_WO``: PointBarriers with a PolytopeBarrier."""
    frame = _unique_frame_name(plant, body.body_frame().name())
    X_BG = inspector.GetPoseInFrame(ga)
    polytope = ConvexPolytope.FromShape(
        inspector.GetShape(gb), X_WO, inspector.GetConvexHull(gb)
    )
    if cover is None:
        balls = [(X_BG.translation(), inspector.GetShape(ga).radius(), name)]
    else:
        balls = [
            (X_BG @ c, cover.radius_m, f"{name}#{k}")
            for k, c in enumerate(cover.centers_G)
        ]
    shape_name = name.split("@")[0]
    return [
        PointBarrier(
            barrier=PolytopeBarrier(polytope, radius + margin, name=shape_name),
            point=ControlPoint(frame, tuple(float(x) for x in p_BQ)),
            name=label,
        )
        for p_BQ, radius, label in balls
    ]


_POLYTOPES = (Box, Convex, Mesh)
_ITERATIVE = (Convex, Mesh, Capsule)
"""SceneGraph's pair query of a Capsule against these is iterative and
measured to overestimate (docs/velocity.md, "Accuracy")."""


def _distance_rows(
    plant,
    scene_graph,
    obstacles,
    robot_geometry,
    welded,
    label,
    margin,
    self_collision,
    exclude,
    unsupported,
    cover_tolerance_m,
    influence_distance_m,
):
    """The rows of ``distance_queries=True``: every (obstacle, moving robot
    geometry) pair, then the self-collision pairs. A robot Sphere against a
    Convex or Mesh gets the exact polytope row (a PointBarrier); a pair of
    polytopes is refused; the others are SceneGraph's pair query, each
    checked to be one SceneGraph measures."""
    inspector = scene_graph.model_inspector()
    query = SceneQueries(plant, scene_graph).Update(plant.CreateDefaultContext())
    moving = [(g, b) for g, b in robot_geometry if int(b.index()) not in welded]
    pairs = [
        (rid, oid, f"{name}@{label[rid]}", X_WO, body)
        for oid, name, X_WO in obstacles
        for rid, body in moving
        if not inspector.CollisionFiltered(oid, rid)
    ]
    if self_collision:
        for k, (ga, ba) in enumerate(moving):
            for gb, bb in moving[k + 1 :]:
                a, b = int(ba.index()), int(bb.index())
                if a == b or frozenset((a, b)) in exclude:
                    continue
                if inspector.CollisionFiltered(ga, gb):
                    continue
                pairs.append((ga, gb, f"{label[ga]}|{label[gb]}", None, ba))
    rows, inexact = [], []
    for ga, gb, name, X_WO, body in pairs:
        shape_a, shape_b = inspector.GetShape(ga), inspector.GetShape(gb)
        kinds = f"a {type(shape_a).__name__} and a {type(shape_b).__name__}"
        if (
            isinstance(shape_a, Sphere)
            and isinstance(shape_b, Convex | Mesh)
            and X_WO is not None
        ):  # a robot ball and an obstacle polytope: the exact row
            rows += _exact_rows(plant, inspector, ga, gb, body, X_WO, name, margin)
            continue
        if (
            isinstance(shape_a, Capsule)
            and isinstance(shape_b, Convex | Mesh)
            and X_WO is not None
        ):  # a robot capsule: its sphere cover's exact rows
            cover = sphere_cover(shape_a, tolerance_m=cover_tolerance_m)
            rows += _exact_rows(
                plant, inspector, ga, gb, body, X_WO, name, margin, cover
            )
            continue
        if isinstance(shape_a, _POLYTOPES) and isinstance(shape_b, _POLYTOPES):
            unsupported(
                gb,
                f"row {name!r} is a pair of polytopes ({kinds}), whose closest "
                "features switch within a period by more than the sampled-data "
                "margin covers (the shortfall is first order in the period: "
                "docs/velocity.md); cover the robot geometry by spheres "
                "(distance_queries=False: its spheres, or control_points from "
                "ptsf_drake.scene.sphere_cover) for exact rows",
            )
            continue
        if any(
            (isinstance(x, Capsule) and isinstance(y, _ITERATIVE))
            or (isinstance(x, Sphere) and isinstance(y, Convex | Mesh))
            for x, y in ((shape_a, shape_b), (shape_b, shape_a))
        ):
            inexact.append(f"{name!r} ({kinds})")
        try:
            pair_distance(query, ga, gb)
        except RuntimeError:
            unsupported(
                gb,
                f"SceneGraph has no signed distance between {kinds}"
                f" (row {name!r}); a HalfSpace is measured only against a Sphere",
            )
            continue
        rows.append(
            SceneDistanceBarrier(
                scene_graph=scene_graph,
                geometry_a=ga,
                geometry_b=gb,
                margin_m=margin,
                name=name,
                influence_distance_m=influence_distance_m,
            )
        )
    if inexact:
        warnings.warn(
            "SceneGraph solves these pairs iteratively and overestimates their "
            "distance (by up to 2 mm at 1 mm; docs/velocity.md, Accuracy): "
            + ", ".join(inexact)
            + "; add margin_m for it, or use distance_queries=False (a capsule's "
            "sphere cover, with exact rows against a Convex or Mesh)",
            UserWarning,
            stacklevel=3,
        )
    return rows


def _excluded_body_pairs(plant, robot, pairs) -> set:
    """``self_collision_exclude`` as a set of frozensets of body indices."""
    bodies = [
        plant.get_body(index)
        for instance in sorted(robot, key=int)
        for index in plant.GetBodyIndices(instance)
    ]
    by_name: dict[str, list[int]] = {}
    for body in bodies:
        by_name.setdefault(body.name(), []).append(int(body.index()))
    ours = {int(body.index()) for body in bodies}

    def resolve(item) -> list[int]:
        if isinstance(item, str):
            if item not in by_name:
                raise ConfigurationError(
                    f"self_collision_exclude names body {item!r}, which is not a "
                    f"body of robot_instances; its bodies: {', '.join(by_name)}"
                )
            return by_name[item]
        index = getattr(item, "index", None)
        if callable(index) and int(index()) in ours:
            return [int(index())]
        raise ConfigurationError(
            f"self_collision_exclude holds {item!r}; each entry must be a pair "
            "(body_a, body_b) of body names or bodies of robot_instances"
        )

    out = set()
    for pair in pairs:
        if isinstance(pair, str) or len(pair) != 2:
            raise ConfigurationError(
                f"self_collision_exclude holds {pair!r}; each entry must be a "
                "pair (body_a, body_b)"
            )
        for a in resolve(pair[0]):
            for b in resolve(pair[1]):
                out.add(frozenset((a, b)))
    return out


def _self_collision_rows(plant, inspector, spheres, exclude, margin):
    """One row per pair of spheres on two bodies, unless the pair is excluded:
    by the collision filters (every pair of their geometries), by a joint
    between the bodies when one has no geometry (MultibodyPlant's default
    filter), or by ``exclude``."""
    joined = {
        frozenset((int(j.parent_body().index()), int(j.child_body().index())))
        for j in (plant.get_joint(i) for i in plant.GetJointIndices())
    }
    rows = []
    for k, a in enumerate(spheres):
        for b in spheres[k + 1 :]:
            bodies = frozenset((a.body, b.body))
            if a.body == b.body or bodies in exclude:
                continue
            if a.geometries and b.geometries:
                if all(
                    inspector.CollisionFiltered(ga, gb)
                    for ga in a.geometries
                    for gb in b.geometries
                ):
                    continue
            elif bodies in joined:
                continue
            rows.append(
                SelfCollisionBarrier(
                    point_a=a.point,
                    point_b=b.point,
                    radius_m=a.radius_m + b.radius_m + margin,
                    name=f"{a.name}|{b.name}",
                )
            )
    return rows


def _robot_spheres(
    plant, inspector, robot_geometry, welded, label, tolerance_m, unsupported
):
    spheres = []
    for gid, body in robot_geometry:
        if int(body.index()) in welded:
            continue  # a body welded to the world: its points cannot move
        frame = _unique_frame_name(plant, body.body_frame().name())
        X_BG = inspector.GetPoseInFrame(gid)
        shape = inspector.GetShape(gid)
        name = label[gid]
        if isinstance(shape, Sphere):
            p_BQ = tuple(float(x) for x in X_BG.translation())
            spheres.append(
                _RobotSphere(
                    ControlPoint(frame, p_BQ),
                    shape.radius(),
                    name,
                    (gid,),
                    int(body.index()),
                )
            )
        elif isinstance(shape, Capsule | Cylinder):
            cover = sphere_cover(shape, tolerance_m=tolerance_m)
            for k, c_G in enumerate(cover.centers_G):
                p_BQ = tuple(float(x) for x in X_BG @ c_G)
                spheres.append(
                    _RobotSphere(
                        ControlPoint(frame, p_BQ),
                        cover.radius_m,
                        f"{name}#{k}",
                        (gid,),
                        int(body.index()),
                    )
                )
        else:
            unsupported(
                gid,
                f"a robot {type(shape).__name__} cannot be a control point; "
                + _FIX_ROBOT,
            )
    return spheres


def _explicit_points(plant, control_points, robot_geometry):
    points = []
    for item in control_points:
        if not (
            isinstance(item, tuple)
            and len(item) == 2
            and isinstance(item[0], ControlPoint)
        ):
            raise ConfigurationError(
                f"control_points holds {item!r}; each entry must be a "
                "(ControlPoint, radius_m) pair"
            )
        cp, r = item
        if not plant.HasFrameNamed(cp.frame):
            raise ConfigurationError(
                f"control point {cp!r}: frame {cp.frame!r} is not a frame of the plant"
            )
        points.append((cp, as_nonnegative(r, f"the radius of {cp!r}")))
    by_body: dict[int, list] = {}
    for gid, body in robot_geometry:
        by_body.setdefault(int(body.index()), []).append(gid)
    frames = [cp.frame for cp, _ in points]
    spheres = []
    for k, (cp, radius) in enumerate(points):
        label = cp.frame
        if frames.count(cp.frame) > 1:
            label = f"{cp.frame}#{frames[:k].count(cp.frame)}"
        body = plant.GetFrameByName(_unique_frame_name(plant, cp.frame)).body()
        geometries = tuple(by_body.get(int(body.index()), ()))
        spheres.append(_RobotSphere(cp, radius, label, geometries, int(body.index())))
    return spheres
