r"""Rows from SceneGraph's signed distance: any pair of convex shapes, meshes too.

At relative degree 1 (the velocity filter, ``velocity_filter.py``) a row needs
only h and ``b = dh/dq``, no Hessian. For two proximity geometries A (on a
robot body) and B (an obstacle, or a geometry on another robot body),
SceneGraph's ``ComputeSignedDistancePairClosestPoints`` gives the signed
distance phi, the witness points Ca on A and Cb on B and the unit normal
``nhat_BA_W`` (the direction in which moving A away from B increases phi).
With the witness points held fixed on their bodies, the translational
Jacobians of Ca and Cb (``CalcJacobianTranslationalVelocity``) give

.. math:: h = \phi(A, B) - \text{margin}, \qquad
          b^T = \frac{\partial \phi}{\partial q}
              = \hat n_{BA}^T (J_{Ca} - J_{Cb})

(the form Drake's ``MinimumDistanceLowerBoundConstraint`` uses). It holds
wherever the witness pair is unique (the distance is then differentiable):
for smooth strictly convex shapes everywhere outside contact; for polytopes
(Box, Convex, a Mesh's convex hull) except where the closest features switch
(e.g. two faces parallel), where phi has a concave kink and b jumps.

SceneGraph's support (its query's table): every pair of Box, Capsule,
Convex, Cylinder, Ellipsoid, Mesh (its convex hull) and Sphere; a HalfSpace
only against a Sphere. A Mesh stands for its convex hull, which contains it:
a row keeps A out of the hull.

**The query object.** :class:`SceneQueries` holds a context of the scene's
``SceneGraph`` alone, whose source-pose input (the plant's) is fixed to the
plant's geometry poses at the filter's own plant context
(:class:`~ptsf_drake.robot_terms.RobotTerms`, set to q every tick); the
query object is its query output port. The filter's plant must be the one
registered with that SceneGraph (e.g. the controller's copy of the scene,
built with ``AddMultibodyPlantSceneGraph``), and the scene must have no other
geometry source with frames (their poses would be unset; refused).

**The broadphase** (``influence_distance_m``, default inf: off). A pair query
per row per tick is the rows' cost. For revolute chains every point of a
moving geometry moves by at most ``sum_j L_j |dq_j|`` between two
configurations (L_j the distance from joint j's origin to the geometry's
farthest point, bounded along the chain), and a distance changes by at most
the largest displacement of either geometry (it is 1-Lipschitz), so

.. math:: h(q) \ge \underline h(q) = h(q_k) - \sum_j L_j |q_j - q_{k,j}|

with q_k where the row was last measured. Each tick computes this bound for
every row (one product); a row whose bound exceeds its influence distance D
is not measured: its h is the bound (a certified lower bound of the true
h) and its b is 0, so it constrains nothing; the other rows are measured
and their bound reset. **Why it is sound**: the true h of a skipped row is
> D at every tick it is skipped, and it re-enters the QP at the first tick
its bound reaches D, with h >= D - s_max dt (s_max = sum_j L_j |v_j|max,
the most it can lose in one period). Choose D >= s_max dt + the stopping
distance (``s_max^2 / (2 a)`` with an acceleration bound a of the point)
and h stays > 0 while a row is skipped, and the row can still brake after;
with ``D >= (s_max + mu) / alpha(D)`` (alpha the schedule's gain: the ESf's
rho) the skipped row would be inactive at every command in the box, so the
QP and its command are the same as with every row measured.

**Relative degree 1 only.** The rows give no ``hddot_drift`` (it needs the
distance's Hessian): :class:`SceneDistanceRows` has ``second_order = False``
and the torque filter (``engine/levels.py``'s TorqueLevel) refuses it with a
:class:`~ptsf_drake.errors.ConfigurationError`.
"""

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    Box,
    Capsule,
    Convex,
    Cylinder,
    Ellipsoid,
    GeometryId,
    Mesh,
    Role,
    SceneGraph,
    Sphere,
)
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable

from ptsf_drake.barriers.blocks import RowBlock
from ptsf_drake.barriers.chain import point_chain
from ptsf_drake.checks import as_finite
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import RobotTerms


class SceneQueries:
    """A SceneGraph context whose geometry poses are a plant context's.

    Args:
        plant: a finalized plant registered with ``scene_graph``.
        scene_graph: its SceneGraph.
    """

    def __init__(self, plant: MultibodyPlant, scene_graph: SceneGraph):
        inspector = scene_graph.model_inspector()
        if not (
            plant.is_finalized()
            and plant.geometry_source_is_registered()
            and inspector.SourceIsRegistered(plant.get_source_id())
        ):
            raise ConfigurationError(
                "the filter's plant is not registered with the scene_graph of its "
                "distance rows: give the filter the plant built with that "
                "scene_graph (AddMultibodyPlantSceneGraph), finalized"
            )
        world = inspector.world_frame_id()
        others = [
            inspector.GetName(source)
            for source in inspector.GetAllSourceIds()
            if source != plant.get_source_id()
            and any(f != world for f in inspector.FramesForSource(source))
        ]
        if others:
            raise ConfigurationError(
                "the distance rows set only the plant's geometry poses, but the "
                f"scene_graph has other sources with frames ({', '.join(others)}); "
                "give the filter a scene of the plant alone (e.g. the "
                "controller's copy)"
            )
        self.plant = plant
        self.scene_graph = scene_graph
        self.inspector = inspector
        self.context = scene_graph.CreateDefaultContext()
        self._poses_port = plant.get_geometry_pose_output_port()
        self._fixed = scene_graph.get_source_pose_port(plant.get_source_id()).FixValue(
            self.context, self._poses_port.Allocate()
        )
        self._query_port = scene_graph.get_query_output_port()

    def Update(self, plant_context):
        """The query object at the plant's configuration in ``plant_context``."""
        poses = self._poses_port.Eval(plant_context)
        self._fixed.GetMutableData().set_value(poses)
        return self._query_port.Eval(self.context)


def pair_distance(query, id_a: GeometryId, id_b: GeometryId):
    """SceneGraph's signed distance of (A, B), its witness points and normal
    as (phi, p_ACa, p_BCb, nhat_BA_W), in the order (A, B) asked."""
    r = query.ComputeSignedDistancePairClosestPoints(id_a, id_b)
    if r.id_A == id_a:
        return r.distance, r.p_ACa, r.p_BCb, r.nhat_BA_W
    return r.distance, r.p_BCb, r.p_ACa, -r.nhat_BA_W


class SceneDistanceRows(RowBlock):
    """Every :class:`SceneDistanceBarrier` of one SceneGraph as one block:
    one SceneGraph pair query per row, and one Jacobian call per moving
    frame for all the witness points on it.

    ``hddot_drift`` is NaN: the rows are for a relative-degree-1 filter."""

    second_order = False

    @classmethod
    def group_key(cls, item):
        return (cls, id(item.scene_graph))

    def __init__(self, items, rows, plant, points, inputs):
        self.rows = np.asarray(rows, dtype=int)
        self.items = list(items)
        self._queries = SceneQueries(plant, items[0].scene_graph)
        inspector = self._queries.inspector
        proximity = set(inspector.GetAllGeometryIds(Role.kProximity))
        welded = {int(b.index()) for b in plant.GetBodiesWeldedTo(plant.world_body())}
        self._pairs = []
        for item in self.items:
            sides = []
            for gid in (item.geometry_a, item.geometry_b):
                if gid not in proximity:
                    raise ConfigurationError(
                        f"{item.label}: {gid!r} is not a proximity geometry of "
                        "the scene_graph"
                    )
                body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
                if body is None:
                    raise ConfigurationError(
                        f"{item.label}: geometry {inspector.GetName(gid)!r} is "
                        "not on a body of the filter's plant"
                    )
                moving = int(body.index()) not in welded
                sides.append((body.body_frame(), inspector.GetPoseInFrame(gid), moving))
            if not (sides[0][2] or sides[1][2]):
                raise ConfigurationError(
                    f"{item.label}: both geometries are on bodies welded to the "
                    "world; the distance cannot change"
                )
            self._pairs.append((item.geometry_a, item.geometry_b, *sides))
        # The witness points of each moving frame, in one Jacobian call per
        # frame: (frame, [(row k, side, R_FG, p_FG)], sign per member).
        by_frame: dict[int, tuple] = {}
        for k, (_, _, side_a, side_b) in enumerate(self._pairs):
            for side, (frame, X_FG, moving) in enumerate((side_a, side_b)):
                if moving:
                    entry = by_frame.setdefault(int(frame.index()), (frame, []))
                    entry[1].append(
                        (k, side, X_FG.rotation().matrix(), X_FG.translation())
                    )
        # Per moving frame: its rows, the side (0: A, 1: B) and sign of each
        # member, and the members' geometry poses in the frame, stacked.
        self._frames = [
            (
                frame,
                np.array([k for k, _, _, _ in members]),
                np.array([side for _, side, _, _ in members]),
                np.array([1.0 if side == 0 else -1.0 for _, side, _, _ in members]),
                np.array([R for _, _, R, _ in members]),
                np.array([t for _, _, _, t in members]),
            )
            for frame, members in by_frame.values()
        ]
        self._b = np.zeros((len(self._pairs), plant.num_velocities()))
        self._margin = np.array([item.margin_m for item in self.items])
        # The broadphase (module docstring): per row its influence distance,
        # the bound L (m, nv) of |dh/dq_j|, and h and q where last measured.
        self._influence = np.array([item.influence_distance_m for item in items])
        self._cull = bool(np.isfinite(self._influence).any())
        if self._cull:
            self._L = np.array(
                [_lipschitz_row(plant, inspector, item, welded) for item in items]
            )
            self._h_last = np.full(len(items), -np.inf)
            self._q_last = np.zeros((len(items), plant.num_positions()))
            self.evaluated = np.zeros(len(items), dtype=bool)
        self._world = plant.world_frame()
        self._plant = plant
        # Every pair must be one SceneGraph can measure (its table).
        query = self._queries.Update(plant.CreateDefaultContext())
        for item in self.items:
            try:
                pair_distance(query, item.geometry_a, item.geometry_b)
            except RuntimeError as e:
                raise ConfigurationError(
                    f"{item.label}: SceneGraph has no signed distance for this "
                    f"pair ({e})"
                ) from None

    def fill(self, kin, q, v, A, h, hdot, drift):
        plant, ctx, world = self._plant, kin.context, self._world
        query = self._queries.Update(ctx)
        if self._cull:
            # h >= h_last - L |q - q_last| (the rows' Lipschitz bound): a row
            # whose bound is beyond its influence distance is not measured.
            bound = self._h_last - np.einsum(
                "kj,kj->k", self._L, np.abs(np.asarray(q) - self._q_last)
            )
            near = ~(bound > self._influence)  # NaN (an unbounded row): near
            self.evaluated = near
        else:
            near = None
        if near is None or near.all():
            found = [pair_distance(query, a, b) for a, b, _, _ in self._pairs]
        else:
            far = (math.nan, np.zeros(3), np.zeros(3), np.zeros(3))
            found = [
                pair_distance(query, a, b) if near[k] else far
                for k, (a, b, _, _) in enumerate(self._pairs)
            ]
        # The witness points (in each geometry's frame, by side) and normals.
        witness = np.array([(r[1], r[2]) for r in found])  # (m, 2, 3)
        nhat = np.array([r[3] for r in found])
        b = self._b
        b[:] = 0.0
        kV = JacobianWrtVariable.kV
        for frame, rows, sides, signs, R, t in self._frames:
            if near is not None:
                keep = near[rows]
                if not keep.any():
                    continue
                rows, sides, signs, R, t = (x[keep] for x in (rows, sides, signs, R, t))
            # The witness points fixed on their body (eq. 19), in its frame.
            p_F = np.einsum("kij,kj->ki", R, witness[rows, sides]) + t
            J = plant.CalcJacobianTranslationalVelocity(
                ctx, kV, frame, p_F.T, world, world
            ).reshape(len(rows), 3, -1)
            np.add.at(b, rows, np.einsum("ki,kin->kn", nhat[rows] * signs[:, None], J))
        at = self.rows
        A[at] = b
        values = np.array([r[0] for r in found]) - self._margin
        if near is not None:
            self._h_last[near] = values[near]
            self._q_last[near] = q
            values[~near] = bound[~near]  # a lower bound; b = 0 (inactive)
        h[at] = values
        hdot[at] = b @ v
        drift[at] = math.nan


def _bounding_radius(inspector, gid) -> float:
    """A bound on |p_G| over the geometry's points in its own frame G
    (inf for a shape without one, e.g. a HalfSpace)."""
    shape = inspector.GetShape(gid)
    if isinstance(shape, Sphere):
        return shape.radius()
    if isinstance(shape, Box):
        return 0.5 * float(np.linalg.norm(shape.size()))
    if isinstance(shape, Capsule):
        return 0.5 * shape.length() + shape.radius()
    if isinstance(shape, Cylinder):
        return math.hypot(0.5 * shape.length(), shape.radius())
    if isinstance(shape, Ellipsoid):
        return max(shape.a(), shape.b(), shape.c())
    if isinstance(shape, Convex | Mesh):
        hull = inspector.GetConvexHull(gid)
        V = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
        return float(np.linalg.norm(V, axis=1).max())
    return math.inf


def _lipschitz_row(plant, inspector, item, welded) -> np.ndarray:
    """L (nv,): ``|h(q') - h(q)| <= sum_j L_j |q'_j - q_j|``. Each point of a
    moving geometry moves at most ``L_i |dq_i|`` per revolute joint i (L_i
    the chain's length from joint i's origin to the geometry's farthest
    point, ``curvature.point_chain``), and a distance changes by at most the
    largest displacement of either geometry's points (1-Lipschitz)."""
    L = np.zeros(plant.num_velocities())
    for gid in (item.geometry_a, item.geometry_b):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if int(body.index()) in welded:
            continue
        X_BG = inspector.GetPoseInFrame(gid)
        rho = _bounding_radius(inspector, gid)
        if not math.isfinite(rho):
            return np.full(plant.num_velocities(), math.inf)
        chain = point_chain(plant, body, X_BG.translation(), rho, item.label)
        L[list(chain.velocities)] += chain.lengths_m
    return L


@dataclass(frozen=True, eq=False)
class SceneDistanceBarrier:
    """Keeps proximity geometry A at least ``margin_m`` from geometry B:
    ``h = phi(A, B) - margin_m`` from SceneGraph (module docstring).

    For the velocity filter only (relative degree 1); the torque filter
    refuses it.

    Attributes:
        scene_graph: the SceneGraph that holds both geometries (and the
            filter's plant).
        geometry_a: a geometry on a body of the robot.
        geometry_b: an obstacle (on the world or a body welded to it), or a
            geometry on another body of the robot.
        margin_m: the least distance allowed (>= 0).
        name: a label for logs (default ``"<A>@<B>"`` from the scene's names).
        influence_distance_m: the broadphase (module docstring): while a
            certified lower bound of h exceeds it, the row is not measured
            (h is that bound, b = 0). Default inf: measured every tick.
    """

    scene_graph: SceneGraph
    geometry_a: GeometryId
    geometry_b: GeometryId
    margin_m: float = 0.0
    name: str = ""
    influence_distance_m: float = math.inf

    block_type = SceneDistanceRows
    h_unit = "m"

    def __post_init__(self):
        if not isinstance(self.scene_graph, SceneGraph):
            raise ConfigurationError(
                f"scene_graph={self.scene_graph!r} must be a SceneGraph"
            )
        for field in ("geometry_a", "geometry_b"):
            if not isinstance(getattr(self, field), GeometryId):
                raise ConfigurationError(
                    f"{field}={getattr(self, field)!r} must be a GeometryId"
                )
        if self.geometry_a == self.geometry_b:
            raise ConfigurationError(
                "geometry_a and geometry_b are the same geometry; a distance "
                "row needs two"
            )
        margin = as_finite(self.margin_m, "margin_m")
        if margin < 0:
            raise ConfigurationError(f"margin_m={self.margin_m!r} must be >= 0")
        object.__setattr__(self, "margin_m", margin)
        try:
            influence = float(self.influence_distance_m)
        except (TypeError, ValueError):
            influence = math.nan
        if not influence > 0:
            raise ConfigurationError(
                f"influence_distance_m={self.influence_distance_m!r} must be a "
                "number > 0 (m), or inf (the default: every tick)"
            )
        object.__setattr__(self, "influence_distance_m", influence)

    @property
    def label(self) -> str:
        if self.name:
            return self.name
        inspector = self.scene_graph.model_inspector()
        return (
            f"{inspector.GetName(self.geometry_a)}@{inspector.GetName(self.geometry_b)}"
        )


def scene_distance_rows(
    plant: MultibodyPlant,
    barriers: Sequence[SceneDistanceBarrier],
    q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(h, A) of ``barriers`` at q on ``plant``, with no filter (for tests
    and analysis): ``h`` (m,) and ``A`` (m, n), ``A[i] = dh_i/dq``."""
    terms = RobotTerms(plant)
    terms.SetState(np.asarray(q, float), np.zeros(plant.num_velocities()))
    m, n = len(barriers), plant.num_velocities()
    A, h, hdot, drift = np.zeros((m, n)), np.zeros(m), np.zeros(m), np.zeros(m)
    SceneDistanceRows(list(barriers), np.arange(m), plant, [], {}).fill(
        terms, q, np.zeros(n), A, h, hdot, drift
    )
    return h, A


__all__ = [
    "SceneDistanceBarrier",
    "SceneDistanceRows",
    "SceneQueries",
    "pair_distance",
    "scene_distance_rows",
]
