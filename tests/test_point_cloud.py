"""Point-cloud obstacles: the rows against sphere rows of the same points, the
cloud's processing (voxels, the robot's own points, bad points), the frames,
the time-out and the filter's continuity across clouds."""

import math

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.perception import PointCloud
from pydrake.systems.analysis import Simulator

from ptsf_drake.barriers import SphereBarrier, whole_arm_barriers
from ptsf_drake.barriers.point_cloud import (
    VACANT_H,
    PointCloudObstacle,
    point_cloud_barriers,
    process_cloud,
    voxel_centres,
)
from ptsf_drake.errors import ConfigurationError, StaleSignalError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule
from ptsf_drake.velocity_filter import VelocitySafetyFilter

POINTS = [
    ControlPoint("tip"),
    ControlPoint("link2"),
    ControlPoint("link2", (0, 0, 0.2)),
]
RADII = [0.03, 0.05, 0.04]
Q = np.array([0.4, -0.9])
V = np.array([0.7, -1.1])
VOXEL = 0.02


def _cloud_of(xyz) -> PointCloud:
    xyz = np.asarray(xyz, dtype=float).reshape(-1, 3)
    cloud = PointCloud(xyz.shape[0])
    cloud.mutable_xyzs()[:] = xyz.T
    return cloud


def _positions(plant, q):
    terms = RobotTerms(plant, POINTS).Update(q, np.zeros(2), dynamics=False)
    return np.array([kin.p for kin in terms.points])


def _centres_near_the_arm(plant, rng, count):
    """Voxel centres (of the world grid) 1-12 cm off the control spheres."""
    P = _positions(plant, Q)
    out = []
    while len(out) < count:
        k = rng.integers(len(POINTS))
        u = rng.normal(size=3)
        p = P[k] + u / np.linalg.norm(u) * (RADII[k] + rng.uniform(0.06, 0.16))
        c = (np.floor(p / VOXEL) + 0.5) * VOXEL
        if np.min(np.linalg.norm(P - c, axis=1) - RADII) > 0.04:
            out.append(c)
    return np.unique(np.array(out), axis=0)


def _filter(level, barriers, plant):
    if level == "torque":
        return SafetyFilter(
            plant=plant,
            barriers=barriers,
            schedule=PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25, blend=2.5),
        )
    return VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=ExponentialSchedule(rho=2.0),
        period_s=1e-3,
        curvature_bound=0.0,
    )


def _rows(dut, level, context, t=1.0, q=Q):
    if level == "torque":
        return dut.CalcRows(t, q, V, context)
    return dut.CalcRows(t, q, context)


@pytest.mark.parametrize("level", ["torque", "velocity"])
@pytest.mark.parametrize("per_point", [4, 40], ids=["K cut", "all in range"])
def test_rows_equal_sphere_rows_of_the_same_points(planar_arm, rng, level, per_point):
    """Slot s of control point k is the sphere row (eq. 56) of radius r_k +
    rho + padding at k's s-th nearest centre within that + influence: A, the
    bound with the gains, h and hdot equal the SphereBarrier filter's."""
    cloud = PointCloudObstacle(
        voxel_m=VOXEL, influence_m=0.08, max_rows_per_point=per_point
    )
    centres = _centres_near_the_arm(planar_arm, rng, 30)
    dut = _filter(level, point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm)
    context = dut.CreateDefaultContext()
    dut.get_point_cloud_input_port("cloud").FixValue(context, _cloud_of(centres))
    A, a, h, hdot = _rows(dut, level, context)
    spheres = [
        SphereBarrier(center_m=c, radius_m=cloud.grow_m, name=f"s{j}")
        for j, c in enumerate(centres)
    ]
    ref = _filter(level, whole_arm_barriers(spheres, POINTS, radii_m=RADII), planar_arm)
    A_r, a_r, h_r, hdot_r = _rows(ref, level, ref.CreateDefaultContext())
    P = _positions(planar_arm, Q)
    filled = 0
    for k in range(len(POINTS)):
        dist = np.linalg.norm(centres - P[k], axis=1)
        order = np.argsort(dist, kind="stable")
        near = order[dist[order] <= RADII[k] + cloud.grow_m + cloud.influence_m]
        for s in range(per_point):
            i = k * per_point + s
            if s >= near.size:
                assert h[i] == VACANT_H and not A[i].any()
                continue
            j = near[s] * len(POINTS) + k  # obstacle-major reference rows
            scale = 1.0 + np.abs(A_r[j]).max()
            np.testing.assert_allclose(A[i], A_r[j], rtol=0, atol=1e-12 * scale)
            assert a[i] == pytest.approx(a_r[j], rel=1e-12, abs=1e-12)
            assert h[i] == pytest.approx(h_r[j], rel=1e-12, abs=1e-14)
            assert hdot[i] == pytest.approx(hdot_r[j], rel=1e-12, abs=1e-14)
            filled += 1
    assert filled >= 6  # the scene puts several centres in range
    status = dut.GetCloudStatus(context, "cloud")
    assert status.rows == filled and status.points == len(centres)
    cut = sum(
        np.count_nonzero(
            np.linalg.norm(centres - P[k], axis=1)
            <= RADII[k] + cloud.grow_m + cloud.influence_m
        )
        > per_point
        for k in range(len(POINTS))
    )
    assert status.cut == cut and (cut > 0) == (per_point == 4)


def test_voxel_centres_hold_every_point_within_the_half_diagonal(rng):
    p = rng.uniform(-0.7, 0.9, (5000, 3))
    centres = voxel_centres(p, VOXEL)
    assert len(np.unique(centres, axis=0)) == len(centres)
    from scipy.spatial import cKDTree

    d, i = cKDTree(centres).query(p)
    assert d.max() <= 0.5 * math.sqrt(3) * VOXEL * (1 + 1e-12)
    # Each point's own voxel is the one whose centre is within half an edge
    # on every axis.
    np.testing.assert_array_less(np.abs(p - centres[i]), 0.5 * VOXEL * (1 + 1e-9))
    # The grid is the world's: shifted points in the same voxels, same centres.
    jitter = p + rng.uniform(-1, 1, p.shape) * 1e-4
    same = np.all(np.floor(jitter / VOXEL) == np.floor(p / VOXEL), axis=1)
    np.testing.assert_array_equal(
        voxel_centres(jitter[same], VOXEL), voxel_centres(p[same], VOXEL)
    )


def test_the_robots_own_points_are_removed_and_a_touching_obstacle_kept(planar_arm):
    """Points on the control spheres' surfaces (the arm seen by the camera)
    go; a wall touching the tip's sphere stays, all but its patch within
    the padding, and its rows are positive."""
    cloud = PointCloudObstacle(voxel_m=VOXEL, self_padding_m=0.02)
    P = _positions(planar_arm, Q)
    u = np.random.default_rng(3).normal(size=(600, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    arm = np.concatenate([P[k] + RADII[k] * u for k in range(len(POINTS))])
    # A wall x = const touching the tip's sphere, 30 x 30 cm, every 5 mm.
    g = np.arange(-0.15, 0.1501, 0.005)
    y, z = np.meshgrid(g, g)
    wall = np.column_stack(
        [np.full(y.size, P[0][0] + RADII[0]), P[0][1] + y.ravel(), P[0][2] + z.ravel()]
    )
    frame = process_cloud(
        np.concatenate([arm, wall]).T, RigidTransform(), cloud, P, np.array(RADII)
    )
    own = voxel_centres(arm, VOXEL)
    kept = {tuple(c) for c in np.round(frame.centres / VOXEL * 2).astype(int)}
    assert not kept & {tuple(c) for c in np.round(own / VOXEL * 2).astype(int)}
    wall_voxels = voxel_centres(wall, VOXEL)
    gap = np.min(np.linalg.norm(wall_voxels[:, None] - P[None], axis=2) - RADII, axis=1)
    expected = wall_voxels[gap >= cloud.rho_m + cloud.self_padding_m]
    assert len(expected) > 100
    np.testing.assert_array_equal(
        np.sort(frame.centres.view("f8,f8,f8"), axis=0),
        np.sort(expected.view("f8,f8,f8"), axis=0),
    )
    assert frame.self_removed == frame.voxels - len(expected)
    # Through the filter: the wall's rows hold the tip, every one positive.
    dut = _filter(
        "torque", point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm
    )
    context = dut.CreateDefaultContext()
    dut.get_point_cloud_input_port("cloud").FixValue(
        context, _cloud_of(np.concatenate([arm, wall]))
    )
    h = dut.CalcRows(0.0, Q, V, context)[2]
    assert np.count_nonzero(h[:8] < VACANT_H) == 8 and h.min() > 0


def test_nan_points_are_dropped_and_counted_and_an_empty_cloud_gives_no_rows(
    planar_arm, rng
):
    cloud = PointCloudObstacle(voxel_m=VOXEL, influence_m=0.08)
    centres = _centres_near_the_arm(planar_arm, rng, 12)
    bad = np.full((7, 3), np.nan)
    bad[2] = [np.inf, 0.0, 0.1]
    dut = _filter(
        "torque", point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm
    )
    context = dut.CreateDefaultContext()
    port = dut.get_point_cloud_input_port("cloud")
    port.FixValue(context, _cloud_of(centres))
    clean = dut.CalcRows(0.0, Q, V, context)
    port.FixValue(context, _cloud_of(np.concatenate([bad[:3], centres, bad[3:]])))
    dirty = dut.CalcRows(0.0, Q, V, context)
    for x, y in zip(clean, dirty, strict=True):
        np.testing.assert_array_equal(x, y)
    status = dut.GetCloudStatus(context, "cloud")
    assert (status.received, status.non_finite) == (len(centres) + 7, 7)
    assert status.clouds == 2
    port.FixValue(context, PointCloud(0))
    A, _, h, _ = dut.CalcRows(0.0, Q, V, context)
    assert not A.any() and np.all(h == VACANT_H)
    assert dut.GetCloudStatus(context, "cloud").rows == 0
    # A tick with an empty cloud: the nominal passes (no row binds it).
    context.SetTime(0.5)
    dut.get_state_input_port().FixValue(context, np.r_[Q, V])
    dut.get_nominal_torque_input_port().FixValue(context, np.array([0.3, -0.2]))
    out = dut.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).value()
    tau_free = dut.engine.Solve(0.5, Q, V, np.array([0.3, -0.2])).output
    np.testing.assert_allclose(out, tau_free, rtol=1e-12, atol=1e-12)


def test_an_unknown_frame_names_the_frame_and_what_is_allowed(planar_arm):
    cloud = PointCloudObstacle(frame="camera_link")
    with pytest.raises(
        ConfigurationError, match=r"frame='camera_link'.*'world'.*link2"
    ):
        _filter(
            "torque", point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm
        )
    with pytest.raises(ConfigurationError, match="on_stale='stop'"):
        PointCloudObstacle(on_stale="stop")
    with pytest.raises(ConfigurationError, match="voxel_m=0"):
        PointCloudObstacle(voxel_m=0)


def test_an_unconnected_cloud_port_is_named_at_initialization(planar_arm):
    dut = _filter(
        "torque", point_cloud_barriers(PointCloudObstacle(), POINTS), planar_arm
    )
    context = dut.CreateDefaultContext()
    dut.get_state_input_port().FixValue(context, np.r_[Q, V])
    dut.get_nominal_torque_input_port().FixValue(context, np.zeros(2))
    with pytest.raises(
        ConfigurationError, match="'cloud_point_cloud' is not connected"
    ):
        Simulator(dut, context).Initialize()


@pytest.mark.parametrize("level", ["torque", "velocity"])
def test_a_cloud_in_a_link_frame_gives_the_rows_of_its_world_points(
    planar_arm, rng, level
):
    """The camera on link1 at X_FC: the cloud in the camera frame C gives the
    rows of the same points given in the world."""
    centres = _centres_near_the_arm(planar_arm, rng, 20)
    X_FC = RigidTransform(RollPitchYaw(0.3, -0.2, 1.1), [0.05, 0.1, 0.3])
    plant_context = planar_arm.CreateDefaultContext()
    planar_arm.SetPositions(plant_context, Q)
    X_WF = planar_arm.GetFrameByName("link1").CalcPoseInWorld(plant_context)
    X_CW = (X_WF @ X_FC).inverse()
    in_camera = (X_CW.rotation().matrix() @ centres.T).T + X_CW.translation()
    rows = []
    for frame, X, xyz in (
        ("world", RigidTransform(), centres),
        ("link1", X_FC, in_camera),
    ):
        cloud = PointCloudObstacle(frame=frame, X_FC=X, voxel_m=VOXEL)
        dut = _filter(
            level, point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm
        )
        context = dut.CreateDefaultContext()
        dut.get_point_cloud_input_port("cloud").FixValue(context, _cloud_of(xyz))
        rows.append(_rows(dut, level, context))
    assert np.count_nonzero(rows[0][2] < VACANT_H) >= 6
    for x, y in zip(*rows, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)


def test_a_stale_cloud_is_held_and_flagged_or_raises(planar_arm, rng):
    centres = _centres_near_the_arm(planar_arm, rng, 12)
    for on_stale in ("hold", "raise"):
        cloud = PointCloudObstacle(voxel_m=VOXEL, timeout_s=0.1, on_stale=on_stale)
        dut = _filter(
            "torque", point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm
        )
        context = dut.CreateDefaultContext()
        dut.get_point_cloud_input_port("cloud").FixValue(context, _cloud_of(centres))
        dut.get_cloud_time_input_port("cloud").FixValue(context, [0.4])
        context.SetTime(0.45)  # the filter's clock: its context's time
        fresh = dut.CalcRows(0.45, Q, V, context)
        status = dut.GetCloudStatus(context, "cloud")
        assert not status.stale and status.age_s == pytest.approx(0.05)
        if on_stale == "raise":
            context.SetTime(0.6)
            with pytest.raises(StaleSignalError, match=r"0\.2 s old.*timeout_s=0\.1"):
                dut.CalcRows(0.6, Q, V, context)
            continue
        held = dut.CalcRows(0.45, Q, V, context)  # same gains: same t
        np.testing.assert_array_equal(fresh[2], held[2])
        context.SetTime(0.6)
        dut.CalcRows(0.6, Q, V, context)
        status = dut.GetCloudStatus(context, "cloud")
        assert status.stale and status.age_s == pytest.approx(0.2)
        assert status.clouds == 1  # one cloud, processed once
        vector = dut.get_cloud_status_output_port("cloud").Eval(context)
        assert vector[2] == 1.0


def test_a_speed_bound_grows_each_sphere_by_the_distance_a_point_covers(
    planar_arm, rng
):
    centres = _centres_near_the_arm(planar_arm, rng, 12)
    h = []
    for speed in (0.0, 0.5):
        cloud = PointCloudObstacle(voxel_m=VOXEL, speed_bound_m_s=speed)
        dut = _filter(
            "torque", point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm
        )
        context = dut.CreateDefaultContext()
        dut.get_point_cloud_input_port("cloud").FixValue(context, _cloud_of(centres))
        dut.get_cloud_time_input_port("cloud").FixValue(context, [0.96])
        context.SetTime(1.0)
        h.append(dut.CalcRows(1.0, Q, V, context)[2])
    filled = h[0] < VACANT_H
    assert np.count_nonzero(filled) >= 6
    R = np.repeat(RADII, 8)[filled] + 0.5 * math.sqrt(3) * VOXEL + 0.02
    d2 = h[0][filled] + R**2  # |p - c|^2
    np.testing.assert_allclose(h[1][filled], d2 - (R + 0.5 * 0.04) ** 2, rtol=1e-12)


def _tick(dut, level, context, t, nominal):
    context.SetTime(t)
    if level == "torque":
        dut.get_state_input_port().FixValue(context, np.r_[Q, V])
        dut.get_nominal_torque_input_port().FixValue(context, nominal)
    else:
        dut.get_state_input_port().FixValue(context, np.r_[Q, np.zeros(2)])
        dut.get_nominal_velocity_input_port().FixValue(context, nominal)
    return dut.EvalUniquePeriodicDiscreteUpdate(context).get_vector(0).value().copy()


@pytest.mark.parametrize("level", ["torque", "velocity"])
def test_the_filter_is_continuous_across_a_new_cloud_of_the_same_scene(
    planar_arm, rng, level
):
    """A new cloud of the static scene (other pixels in the same voxels, in
    another order, plus a point entering the influence distance) leaves the
    command unchanged; the first cloud changed it (rows were active)."""
    cloud = PointCloudObstacle(voxel_m=VOXEL, influence_m=0.08, max_rows_per_point=200)
    dut = _filter(level, point_cloud_barriers(cloud, POINTS, radii_m=RADII), planar_arm)
    context = dut.CreateDefaultContext()
    port = dut.get_point_cloud_input_port("cloud")
    P = _positions(planar_arm, Q)
    # A wall 3 cm beyond the tip's sphere, across the tip's motion.
    n = RobotTerms(planar_arm, POINTS).Update(Q, V, dynamics=False).points[0].J @ V
    n /= np.linalg.norm(n)
    t1, t2 = np.linalg.svd(n[None])[2][1:]
    g = rng.uniform(-0.1, 0.1, (800, 2))
    wall = P[0] + n * (RADII[0] + 0.045) + g[:, :1] * t1 + g[:, 1:] * t2
    nominal = 6.0 * (
        np.linalg.pinv(
            RobotTerms(planar_arm, POINTS).Update(Q, V, dynamics=False).points[0].J
        )
        @ n
    )
    port.FixValue(context, PointCloud(0))
    free = _tick(dut, level, context, 0.2, nominal)
    port.FixValue(context, _cloud_of(wall))
    first = _tick(dut, level, context, 0.2, nominal)
    seen = dut.GetCloudStatus(context, "cloud")
    assert np.linalg.norm(first - free) > 1e-3 * np.linalg.norm(free)
    # The same voxels from other pixels, shuffled, and one far point added.
    cells = np.floor(wall / VOXEL)
    again = (cells + rng.uniform(0.01, 0.99, cells.shape)) * VOXEL
    far = (np.floor((P[2] - t1 * (RADII[2] + 0.08)) / VOXEL) + 0.5) * VOXEL
    gaps = np.linalg.norm(P - far, axis=1) - RADII - cloud.rho_m
    assert gaps.min() > cloud.self_padding_m and gaps[2] < cloud.influence_m
    port.FixValue(context, _cloud_of(np.concatenate([rng.permutation(again), [far]])))
    second = _tick(dut, level, context, 0.2, nominal)
    status = dut.GetCloudStatus(context, "cloud")
    assert status.clouds == 3 and status.points == seen.points + 1
    assert status.cut == 0 and status.rows == seen.rows + 1  # the far point's row
    np.testing.assert_allclose(second, first, rtol=1e-9, atol=1e-12)


def test_a_centre_its_rows_allow_is_never_taken_for_the_robot(planar_arm, rng):
    """The rows' radius is the removal radius: a centre survives the
    self-filter exactly when its row's h >= 0 (rows of radius r + rho alone
    would let the arm come where the next cloud hides the obstacle)."""
    cloud = PointCloudObstacle(voxel_m=VOXEL, self_padding_m=0.02)
    P = _positions(planar_arm, Q)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    points = P[0] + u * (RADII[0] + rng.uniform(0.0, 2 * cloud.grow_m, (400, 1)))
    centres = voxel_centres(points, VOXEL)
    gap = np.linalg.norm(centres[:, None] - P[None], axis=2) - RADII
    centres = centres[np.all(gap[:, 1:] > cloud.grow_m, axis=1)]  # the tip's only
    frame = process_cloud(centres.T, RigidTransform(), cloud, P, np.array(RADII))
    survived = {tuple(c) for c in frame.centres}
    R = RADII[0] + cloud.grow_m
    h = np.sum((centres - P[0]) ** 2, axis=1) - R**2
    kept = np.array([tuple(c) in survived for c in centres])
    assert 20 < kept.sum() < len(centres) - 20
    np.testing.assert_array_equal(kept, h >= 0)


def test_self_spheres_remove_the_points_of_parts_without_control_points(planar_arm):
    shoulder = ControlPoint("link1", (0.0, 0.0, 0.25))
    P = _positions(planar_arm, Q)
    plant_context = planar_arm.CreateDefaultContext()
    planar_arm.SetPositions(plant_context, Q)
    X_WL = planar_arm.GetFrameByName("link1").CalcPoseInWorld(plant_context)
    c = X_WL @ np.array([0.0, 0.0, 0.25])
    around = c + np.array([[0.05, 0, 0], [0, 0.05, 0], [0, 0, -0.05]])
    for spheres, left in (((), 3), (((shoulder, 0.06),), 0)):
        cloud = PointCloudObstacle(voxel_m=1e-3, self_spheres=spheres)
        dut = _filter(
            "torque",
            point_cloud_barriers(cloud, POINTS[:1], radii_m=RADII[:1]),
            planar_arm,
        )
        context = dut.CreateDefaultContext()
        dut.get_point_cloud_input_port("cloud").FixValue(context, _cloud_of(around))
        dut.CalcRows(0.0, Q, V, context)
        assert dut.GetCloudStatus(context, "cloud").points == left
    assert np.min(np.linalg.norm(around - P[0], axis=1)) > 0.1
    with pytest.raises(ConfigurationError, match="self_spheres entry"):
        PointCloudObstacle(self_spheres=((shoulder,),))
