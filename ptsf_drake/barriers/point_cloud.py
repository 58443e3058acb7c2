r"""Obstacles the robot sees: sphere rows (eq. 56) from a depth camera's point cloud.

A :class:`PointCloudObstacle` names a cloud: the filter's abstract input
port ``"<name>_point_cloud"`` (a Drake ``PointCloud``, e.g. from
``DepthImageToPointCloud``), the frame its points are expressed in (the
world, or a frame of the plant, e.g. a camera on a link) with the camera's
pose ``X_FC`` in it, and an optional ``"<name>_cloud_time"`` port (the
capture time, e.g. ``RgbdSensor.image_time_output_port()``, or the time of
the sample that holds the image).

**Each new cloud** (:func:`process_cloud`, once per cloud, at the tick it
arrives):

1. its points to the world, ``p_W = X_WF(q) X_FC p_C``;
2. the non-finite points dropped and counted (a depth camera's invalid
   pixels: too near, too far, no return);
3. voxel down-sampling on a grid fixed in the world (edge ``voxel_m``, cells
   ``[i s, (i + 1) s)``): each occupied voxel becomes its *centre*, so that
   every point seen lies within ``rho = (sqrt 3 / 2) voxel_m`` (the half
   diagonal) of a kept centre, and a static scene seen twice gives the same
   centres (the rows do not jitter between clouds);
4. the robot's own points removed: a centre strictly within ``r_k + rho +
   self_padding_m`` of control point k (the filter's sphere of radius r_k
   around it), or of a ``self_spheres`` entry, is the robot's (or too close
   to it to be told apart);
5. a k-d tree of the centres (``scipy.spatial.cKDTree``).

**Each tick** (:class:`CloudRows`): control point k gets the rows of its
``max_rows_per_point`` nearest centres c within ``R_k + influence_m``, each
the sphere of eq. 56 with radius ``R_k = r_k + rho + self_padding_m``: the
robot's removal radius, so that the rows keep every obstacle centre outside
it, and a later cloud never removes a seen obstacle as the robot's own:

.. math:: h = \|p_k - c\|^2 - R_k^2, \quad b = 2 (p_k - c)^T J_k,
          \quad \ddot h_{drift} = 2 (p_k - c)^T \dot J_k v + 2 |J_k v|^2,

equal to a :class:`~ptsf_drake.barriers.SphereBarrier` row at c
(``tests/test_point_cloud.py``). A slot with no centre in range is vacant:
``b = 0``, ``h = VACANT_H``, a row that no command can violate.

**What holds** (``docs/perception.md``): for a cloud's points that are static
until the next cloud, h >= 0 of their rows keeps each control sphere
``rho + self_padding_m`` from every centre kept, i.e. at least
``self_padding_m`` outside every occupied voxel. A point
enters the rows at clearance ``influence_m``, which no control point crosses
in one tick at a sane speed (1 m/s at 1 kHz: 1 mm), so a row never appears
violated. Only the nearest ``max_rows_per_point`` are rows: a point beyond
them (``cut`` counts the control points where that happened) is at least as
far as the last row's, and becomes a row as soon as it is among the nearest,
within one tick's travel of it. A point moving between clouds at most
``speed_bound_m_s`` is covered by growing every sphere by ``speed_bound_m_s
* age``, the cloud's age at the tick (optional; needs the time input).
Space the camera does not see is not covered.
"""

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import Role
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import BodyIndex
from scipy.spatial import cKDTree

from ptsf_drake.barriers.base import row_dots, row_products
from ptsf_drake.barriers.blocks import RowBlock, _index
from ptsf_drake.barriers.curvature import point_curvature_bound
from ptsf_drake.checks import as_nonnegative
from ptsf_drake.errors import ConfigurationError, StaleSignalError
from ptsf_drake.robot_terms import ControlPoint

VACANT_H = 1.0e6
"""h (m^2) of a row slot that holds no point: its row ``0 >= -k0 h`` (or
``0 >= -alpha h + mu``) holds for every command."""

_NO_CENTRES = np.zeros((0, 3))

ON_STALE = ("hold", "raise")
"""What the filter does with a cloud older than ``timeout_s``: ``"hold"``
keeps its rows (sound for the points it saw while they stay put) and raises
the status flag ``stale``; ``"raise"`` stops the run with a
:class:`~ptsf_drake.errors.StaleSignalError`."""


def _positive(value, what: str) -> float:
    if isinstance(value, bool) or not (
        isinstance(value, int | float) and math.isfinite(value) and value > 0
    ):
        raise ConfigurationError(f"{what}={value!r} must be a finite number > 0")
    return float(value)


@dataclass(frozen=True)
class PointCloudObstacle:
    """A depth camera's point cloud as obstacles (module docstring).

    Args:
        name: the obstacle's name; the filter's ports are
            ``"<name>_point_cloud"`` and ``"<name>_cloud_time"``.
        frame: the frame F the cloud's points are given in: ``"world"`` or
            a frame of the controller's plant (a camera on a link).
        X_FC: the camera's pose in F (default identity: the points are in
            F itself). A fixed camera in the world: ``frame="world",
            X_FC=X_WC``.
        voxel_m: the voxel's edge; each row's sphere is grown by its half
            diagonal ``rho = (sqrt 3 / 2) voxel_m`` and the padding.
        influence_m: a centre farther than this from a control sphere's
            grown surface gives no row.
        max_rows_per_point: the rows of each control point (its nearest
            centres).
        self_padding_m: a centre within ``r_k + rho + self_padding_m`` of
            control point k is the robot's own and is removed; the rows keep
            centres that far (:attr:`grow_m`). It covers the robot's
            geometry outside its control spheres and its motion between the
            cloud's capture and its processing.
        timeout_s: a cloud older than this (by its ``cloud_time`` input) is
            stale (None: never).
        on_stale: ``"hold"`` or ``"raise"`` (:data:`ON_STALE`).
        speed_bound_m_s: a bound on the speed of the points between clouds
            (optional); each sphere is grown by it times the cloud's age, so
            that points moving that fast stay covered.
        self_spheres: more of the robot's spheres, ``(ControlPoint,
            radius_m)`` pairs, whose points are removed too (the robot's
            parts that carry no control point, e.g. its base links:
            :func:`robot_geometry_spheres`).
    """

    name: str = "cloud"
    frame: str = "world"
    X_FC: RigidTransform = dataclasses.field(default_factory=RigidTransform)
    voxel_m: float = 0.02
    influence_m: float = 0.10
    max_rows_per_point: int = 8
    self_padding_m: float = 0.02
    timeout_s: float | None = None
    on_stale: str = "hold"
    speed_bound_m_s: float = 0.0
    self_spheres: tuple = ()

    def __post_init__(self):
        _positive(self.voxel_m, "voxel_m")
        _positive(self.influence_m, "influence_m")
        as_nonnegative(self.self_padding_m, "self_padding_m")
        as_nonnegative(self.speed_bound_m_s, "speed_bound_m_s")
        k = self.max_rows_per_point
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ConfigurationError(f"max_rows_per_point={k!r} must be an int >= 1")
        if self.timeout_s is not None:
            _positive(self.timeout_s, "timeout_s")
        if self.on_stale not in ON_STALE:
            raise ConfigurationError(
                f"on_stale={self.on_stale!r} must be one of {', '.join(ON_STALE)}"
            )
        spheres = tuple(self.self_spheres)
        for item in spheres:
            ok = isinstance(item, tuple) and len(item) == 2
            if not (ok and isinstance(item[0], ControlPoint)):
                raise ConfigurationError(
                    f"self_spheres entry {item!r} must be (ControlPoint, radius_m)"
                )
            as_nonnegative(item[1], "self_spheres radius_m")
        object.__setattr__(self, "self_spheres", spheres)
        if not isinstance(self.X_FC, RigidTransform):
            raise ConfigurationError(f"X_FC={self.X_FC!r} must be a RigidTransform")

    @property
    def rho_m(self) -> float:
        """The voxel's half diagonal: every point seen is this close to a
        kept centre."""
        return 0.5 * math.sqrt(3.0) * self.voxel_m

    @property
    def grow_m(self) -> float:
        """How far each row's sphere reaches beyond the control sphere:
        ``rho + self_padding_m``. A row then keeps every centre it holds
        outside the robot's removal radius ``r_k + rho + self_padding_m``,
        so a centre seen once is never taken for the robot's own later."""
        return self.rho_m + self.self_padding_m

    @property
    def cloud_port(self) -> str:
        return f"{self.name}_point_cloud"

    @property
    def time_port(self) -> str:
        return f"{self.name}_cloud_time"


@dataclass
class CloudFrame:
    """One processed cloud (:func:`process_cloud`)."""

    centres: np.ndarray
    """The kept voxel centres, (N, 3), world frame."""
    tree: cKDTree | None
    """Their k-d tree (None when there are none)."""
    received: int
    """Points in the cloud as received."""
    non_finite: int
    """Points dropped as NaN or infinite."""
    voxels: int
    """Occupied voxels (before the robot's own were removed)."""
    self_removed: int
    """Voxels removed as the robot's."""


def voxel_centres(p_W: np.ndarray, voxel_m: float) -> np.ndarray:
    """The centres of the occupied voxels of a world grid (cells ``[i s, (i +
    1) s)``), (M, 3) float64, of finite points ``p_W`` (N, 3)."""
    p_W = np.asarray(p_W)
    return _voxel_centres(p_W[:, 0], p_W[:, 1], p_W[:, 2], voxel_m)


def _voxel_centres(x, y, z, voxel_m: float) -> np.ndarray:
    """:func:`voxel_centres` of the coordinates' arrays: one sort of the
    cells' keys."""
    if x.size == 0:
        return np.zeros((0, 3))
    inv = x.dtype.type(1.0 / voxel_m)
    cells = []
    for u in (x, y, z):
        c = np.floor(u * inv).astype(np.int32)
        low = int(c.min())
        c -= low
        cells.append((c, low, int(c.max()) + 1))
    (i, li, si), (j, lj, sj), (k, lk, sk) = cells
    # One key per cell: int32 while the cells' box fits (a 2 cm grid over
    # 25 m a side), else int64.
    dtype = np.int32 if si * sj * sk < 2**31 else np.int64
    key = i.astype(dtype) * dtype(sj * sk)
    key += j * dtype(sk)
    key += k
    key.sort()
    first = np.empty(key.size, dtype=bool)
    first[0] = True
    np.not_equal(key[1:], key[:-1], out=first[1:])
    key = key[first]
    out = np.empty((key.size, 3))
    out[:, 0] = key // (sj * sk) + li
    out[:, 1] = (key // sk) % sj + lj
    out[:, 2] = key % sk + lk
    out += 0.5
    out *= voxel_m
    return out


def process_cloud(
    xyz_C: np.ndarray,
    X_WC: RigidTransform,
    cloud: PointCloudObstacle,
    robot_centres_m: np.ndarray,
    robot_radii_m: np.ndarray,
) -> CloudFrame:
    """Steps 1-5 of the module docstring on one cloud.

    Args:
        xyz_C: the points (3, N) in the camera frame C (``PointCloud.xyzs()``,
            float32); transformed in float32 (a point within 1e-6 m of a
            voxel's face may fall in its neighbour: covered by ``rho`` to
            that round-off).
        X_WC: the camera's pose in the world at this tick.
        cloud: the obstacle's settings.
        robot_centres_m: the control points' positions (M, 3), world frame.
        robot_radii_m: their spheres' radii (M,).
    """
    xyz = np.asarray(xyz_C)
    received = xyz.shape[1]
    R = X_WC.rotation().matrix()
    t = X_WC.translation()
    f = xyz.dtype.type
    x, y, z = xyz[0], xyz[1], xyz[2]
    # p_W = R p_C + t coordinate by coordinate (no BLAS call for 3 x 3).
    with np.errstate(invalid="ignore"):  # inf * 0 of an invalid pixel: NaN
        p = [
            x * f(R[i, 0]) + y * f(R[i, 1]) + z * f(R[i, 2]) + f(t[i]) for i in range(3)
        ]
        finite = np.isfinite(p[0] + p[1] + p[2])  # a non-finite coordinate: out
    count = int(np.count_nonzero(finite))
    if count < received:
        p = [u[finite] for u in p]
    centres = _voxel_centres(*p, cloud.voxel_m)
    voxels = centres.shape[0]
    if voxels and len(robot_radii_m):
        # Each centre against its nearest robot spheres (a tree of the few
        # spheres): removed when strictly within one's reach.
        spheres = np.asarray(robot_centres_m, dtype=float).reshape(-1, 3)
        reach = np.asarray(robot_radii_m, dtype=float) + cloud.grow_m
        k = min(len(spheres), 8)
        dist, index = cKDTree(spheres).query(
            centres, k=k, distance_upper_bound=float(reach.max())
        )
        dist, index = dist.reshape(voxels, k), index.reshape(voxels, k)
        found = index < len(spheres)
        mine = (found & (dist < reach[np.minimum(index, len(spheres) - 1)])).any(axis=1)
        if k < len(spheres):  # more spheres than looked at: the rest exactly
            unsure = ~mine & found.all(axis=1)
            if unsure.any():
                d2 = np.sum((centres[unsure, None] - spheres[None]) ** 2, axis=2)
                mine[unsure] = (d2 < reach[None] ** 2).any(axis=1)
        centres = centres[~mine]
    tree = cKDTree(centres) if centres.shape[0] else None
    return CloudFrame(
        centres=centres,
        tree=tree,
        received=received,
        non_finite=received - count,
        voxels=voxels,
        self_removed=voxels - centres.shape[0],
    )


@dataclass
class CloudStatus:
    """What a filter did with its cloud at its last tick."""

    time_s: float = math.nan
    """The cloud's capture time (NaN: no cloud yet, or no time input)."""
    age_s: float = math.nan
    """The tick's time minus ``time_s``."""
    stale: bool = False
    """The cloud is older than ``timeout_s``."""
    clouds: int = 0
    """Clouds processed so far."""
    received: int = 0
    """Points in the last cloud, as received (the others likewise)."""
    non_finite: int = 0
    voxels: int = 0
    self_removed: int = 0
    points: int = 0
    """The centres kept (the cloud's obstacles)."""
    rows: int = 0
    """Rows filled at the tick (the others vacant)."""
    cut: int = 0
    """Control points whose ``max_rows_per_point`` rows left out a centre
    within their influence distance."""
    process_s: float = 0.0
    """Seconds spent processing the last new cloud."""

    def as_vector(self) -> np.ndarray:
        return np.array(
            [float(getattr(self, f.name)) for f in dataclasses.fields(self)]
        )


@dataclass(frozen=True)
class CloudRow:
    """One row slot of a cloud on a control point: its ``slot``-th nearest
    centre (built by :func:`point_cloud_barriers`)."""

    cloud: PointCloudObstacle
    point: ControlPoint
    radius_m: float
    slot: int
    name: str = ""

    @property
    def block_type(self):
        return CloudRows

    @property
    def label(self) -> str:
        return self.name or f"{self.cloud.name}@{self.point.frame}#{self.slot}"

    h_unit = "m^2"

    def curvature_bound(self, plant: MultibodyPlant) -> float:
        """lambda of the velocity level's margin (V2-V3 of docs/velocity.md):
        kappa times ``|dh/dp| = 2 |p - c|`` bounded by ``2 * 2 D`` over the
        held period, D = ``r + rho + influence_m`` the farthest centre of a
        row (sound while the point moves less than D in one period)."""
        reach = self.radius_m + self.cloud.grow_m + self.cloud.influence_m
        return point_curvature_bound(plant, self.point) * 4.0 * reach


def point_cloud_barriers(
    cloud: PointCloudObstacle,
    points,
    *,
    radii_m=None,
) -> list[CloudRow]:
    """The rows of ``cloud`` on each control point: ``max_rows_per_point``
    slots per point (``radii_m``: each point's sphere, as for
    :func:`~ptsf_drake.barriers.whole_arm_barriers`)."""
    if not isinstance(cloud, PointCloudObstacle):
        raise ConfigurationError(f"cloud={cloud!r} must be a PointCloudObstacle")
    points = list(points)
    radii = [0.0] * len(points) if radii_m is None else [float(r) for r in radii_m]
    if len(radii) != len(points):
        raise ConfigurationError(
            f"radii_m has {len(radii)} entries; it needs one per point ({len(points)})"
        )
    for r in radii:
        as_nonnegative(r, "radii_m")
    return [
        CloudRow(cloud=cloud, point=point, radius_m=r, slot=s)
        for point, r in zip(points, radii, strict=True)
        for s in range(cloud.max_rows_per_point)
    ]


class CloudRows(RowBlock):
    """The rows of one cloud (module docstring): each control point's slots
    filled from the current :class:`CloudFrame` at every tick.

    The filter hands it each cloud it reads (:meth:`Offer`); a new one is
    processed at the next :meth:`fill`, with the control points where they
    are then.
    """

    @classmethod
    def group_key(cls, item):
        return (cls, item.cloud.name)

    @classmethod
    def control_points(cls, item):
        return (item.point,)

    def __init__(self, items, rows, plant, points, inputs):
        self.rows = np.asarray(rows, dtype=int)
        self.cloud = items[0].cloud
        if any(item.cloud != self.cloud for item in items):
            raise ConfigurationError(
                f"the rows of cloud {self.cloud.name!r} have different settings"
            )
        frame = self.cloud.frame
        if frame != "world" and not plant.HasFrameNamed(frame):
            raise ConfigurationError(
                f"cloud {self.cloud.name!r}: frame={frame!r} is not 'world' nor "
                "a frame of the plant; allowed: 'world' (with X_FC the camera's "
                "pose X_WC) or a frame of the plant, e.g. "
                + ", ".join(_body_frames(plant))
            )
        self._plant = plant
        self._frame = None if frame == "world" else plant.GetFrameByName(frame)
        self._plant_context = None
        self._extra = []
        for point, _ in self.cloud.self_spheres:
            if not plant.HasFrameNamed(point.frame):
                raise ConfigurationError(
                    f"cloud {self.cloud.name!r}: self_spheres frame "
                    f"{point.frame!r} is not a frame of the plant"
                )
            self._extra.append((plant.GetFrameByName(point.frame), point.p_BQ_m))
        self._extra_radii = np.array([r for _, r in self.cloud.self_spheres])
        # Control points of the block (distinct), their radii, each row's.
        keys = list(dict.fromkeys((item.point, item.radius_m) for item in items))
        self._k = np.array([points.index(p) for p, _ in keys], dtype=int)
        self._radii = np.array([r for _, r in keys])
        self._slot_of = {key: i for i, key in enumerate(keys)}
        K = self.cloud.max_rows_per_point
        self._slots = np.full((len(keys), K), -1, dtype=int)  # row per slot
        for row, item in zip(self.rows, items, strict=True):
            self._slots[self._slot_of[(item.point, item.radius_m)], item.slot] = row
        if (self._slots < 0).any():
            raise ConfigurationError(
                f"cloud {self.cloud.name!r}: each control point needs all "
                f"{K} slots (point_cloud_barriers)"
            )
        self._at = _index(self._slots.reshape(-1))
        self._R = self._radii + self.cloud.grow_m
        self._reach = self._R + self.cloud.influence_m
        self.frame: CloudFrame | None = None
        self.status = CloudStatus()
        self._pending = None
        self._last_key = None
        self.row_centres = np.zeros((0, 3))
        """The centres in rows at the last tick (world frame)."""

    # ---- the cloud -------------------------------------------------------

    def Offer(self, cloud, time_s: float | None, now_s: float) -> None:
        """The cloud read at this tick (a ``PointCloud``, or its xyz (3, N)):
        a new one (by its time, or by its points when it has no time) is
        processed at the next fill; checks its age against ``timeout_s``."""
        status = self.status
        if time_s is None:
            xyz = _xyz(cloud)
            new = self._last_key is None or not (
                self._last_key.shape == xyz.shape
                and np.array_equal(self._last_key, xyz)
            )
            if new:
                self._pending = np.array(xyz)
                self._last_key = self._pending
            return
        if self._last_key is None or time_s != self._last_key:
            self._pending = np.array(_xyz(cloud))
            self._last_key = time_s
        status.time_s = time_s
        status.age_s = now_s - time_s
        timeout = self.cloud.timeout_s
        status.stale = timeout is not None and status.age_s > timeout
        if status.stale and self.cloud.on_stale == "raise":
            raise StaleSignalError(
                f"cloud {self.cloud.name!r}: the cloud of t={time_s:g} s is "
                f"{status.age_s:g} s old at t={now_s:g} s, older than "
                f"timeout_s={timeout:g} (on_stale='raise'; 'hold' keeps its "
                "rows and flags it)"
            )

    def _Context(self, q):
        """The block's own plant context at q (made on first use)."""
        if self._plant_context is None:
            self._plant_context = self._plant.CreateDefaultContext()
        self._plant.SetPositions(self._plant_context, q)
        return self._plant_context

    def X_WC(self, q) -> RigidTransform:
        """The camera's pose in the world at q."""
        if self._frame is None:
            return self.cloud.X_FC
        return self._frame.CalcPoseInWorld(self._Context(q)) @ self.cloud.X_FC

    def _Process(self, kin, q) -> None:
        start = time.perf_counter()
        centres, radii = kin.P[self._k], self._radii
        if self._extra:
            context = self._Context(q)
            extra = [
                frame.CalcPoseInWorld(context) @ np.asarray(p_BQ)
                for frame, p_BQ in self._extra
            ]
            centres = np.vstack([centres, extra])
            radii = np.concatenate([radii, self._extra_radii])
        self.frame = process_cloud(
            self._pending, self.X_WC(q), self.cloud, centres, radii
        )
        self._pending = None
        s, f = self.status, self.frame
        s.clouds += 1
        s.received, s.non_finite = f.received, f.non_finite
        s.voxels, s.self_removed, s.points = f.voxels, f.self_removed, len(f.centres)
        s.process_s = time.perf_counter() - start

    # ---- the rows --------------------------------------------------------

    def fill(self, kin, q, v, A, h, hdot, drift):
        if self._pending is not None:
            self._Process(kin, q)
        at_all = self._at
        A[at_all] = 0.0
        h[at_all] = VACANT_H
        hdot[at_all] = 0.0
        drift[at_all] = 0.0
        frame, status = self.frame, self.status
        status.rows = status.cut = 0
        self.row_centres = _NO_CENTRES
        if frame is None or frame.tree is None:
            return
        cloud = self.cloud
        K = cloud.max_rows_per_point
        R, reach = self._R, self._reach
        if cloud.speed_bound_m_s and math.isfinite(status.age_s):
            grow = cloud.speed_bound_m_s * max(status.age_s, 0.0)
            R, reach = R + grow, reach + grow
        P = kin.P[self._k]
        dist, index = frame.tree.query(P, k=K + 1, distance_upper_bound=reach.max())
        near = dist <= reach[:, None]  # (points, K + 1), nearest first
        status.cut = int(np.count_nonzero(near[:, K]))
        point_of, slot_of = np.nonzero(near[:, :K])
        status.rows = point_of.size
        if not point_of.size:
            return
        c = self.row_centres = frame.centres[index[point_of, slot_of]]
        at = self._slots[point_of, slot_of]
        k = self._k[point_of]
        Kmat = kin.K[k]
        d = P[point_of] - c
        row = row_products(d, Kmat)  # (p - c)' [J, Jdot v, J v]   (eq. 56)
        A[at] = 2.0 * row[:, :-2]  # eq. 24
        jv = Kmat[:, :, -1]
        h[at] = row_dots(d, d) - R[point_of] ** 2
        hdot[at] = 2.0 * row[:, -1]
        drift[at] = 2.0 * row[:, -2] + 2.0 * row_dots(jv, jv)


def _xyz(cloud) -> np.ndarray:
    return cloud.xyzs() if hasattr(cloud, "xyzs") else np.asarray(cloud)


def robot_geometry_spheres(
    plant: MultibodyPlant,
    scene_graph,
    robot_instances,
    *,
    role=Role.kPerception,
    exclude_bodies=(),
):
    """A sphere around each geometry of the robot with ``role`` (default:
    what a camera renders): its oriented bounding box's centre, radius its
    half diagonal (it contains the geometry), as ``self_spheres`` for
    :class:`PointCloudObstacle`; none for the bodies named in
    ``exclude_bodies`` (those the control spheres cover: a coarse sphere
    also hides the obstacles next to its body)."""
    instances = set(
        [robot_instances]
        if not isinstance(robot_instances, list | tuple)
        else robot_instances
    )
    inspector = scene_graph.model_inspector()
    out = []
    for gid in inspector.GetAllGeometryIds(role):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if body is None or body.model_instance() not in instances:
            continue
        if body.name() in exclude_bodies:
            continue
        obb = inspector.GetObbInGeometryFrame(gid)
        if obb is None:  # a sphere, capsule, ...: its bounding box instead
            continue
        X_BG = inspector.GetPoseInFrame(gid)
        centre = X_BG @ obb.pose().translation()
        radius = float(np.linalg.norm(obb.half_width()))
        out.append((ControlPoint(body.body_frame().name(), tuple(centre)), radius))
    return out


def _body_frames(plant: MultibodyPlant) -> list[str]:
    """The names of the plant's body frames."""
    return [plant.get_body(i).body_frame().name() for i in _body_indices(plant)]


def _body_indices(plant: MultibodyPlant):
    return [BodyIndex(i) for i in range(plant.num_bodies())]


__all__ = [
    "ON_STALE",
    "VACANT_H",
    "CloudFrame",
    "CloudRow",
    "CloudRows",
    "CloudStatus",
    "PointCloudObstacle",
    "point_cloud_barriers",
    "process_cloud",
    "robot_geometry_spheres",
    "voxel_centres",
]
