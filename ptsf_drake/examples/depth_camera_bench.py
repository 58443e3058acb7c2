"""Point-cloud obstacles: a depth frame's processing and the filter's tick.

The depth-camera example's Panda scene (``examples/depth_camera.py``) is run
to ``--at`` seconds; its last rendered 320 x 240 frame (76 800 points, the
background's pixels invalid) and the arm's state there are then used for:

- the frame's processing (``process_cloud``: the points to the world, NaN
  and infinite points dropped, 2 cm voxel centres, the robot's own points
  removed, the k-d tree), beside Drake's ``PointCloud.VoxelizedDownSample``
  of the same frame (its centroids only), alternated;
- the torque filter's tick at 1 kHz (``EvalUniquePeriodicDiscreteUpdate``,
  the cloud already processed) with the cloud's rows, beside the same
  obstacles given as sphere rows (``SphereBarrier``, what ``scene_barriers``
  makes of SceneGraph spheres): (a) the identical rows (each control point's
  nearest centres), (b) every centre in any row on every control point (all
  pairs, as a scene of spheres gives); alternated A/B, per-repeat medians.

  python -m ptsf_drake.examples.depth_camera_bench
  python -m ptsf_drake.examples.depth_camera_bench --repeats 7 --ticks 300
"""

import argparse
import time

import numpy as np
from pydrake.perception import PointCloud
from pydrake.systems.analysis import Simulator

from ptsf_drake.barriers import SphereBarrier, whole_arm_barriers
from ptsf_drake.barriers.point_cloud import process_cloud
from ptsf_drake.examples import depth_camera
from ptsf_drake.robot_terms import RobotTerms
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule


def _scene(at_s: float):
    setup = depth_camera.MakeDepthCameraDiagram("panda", "camera")
    simulator = Simulator(setup.diagram)
    root = simulator.get_mutable_context()
    plant = setup.plant
    plant.SetPositions(
        plant.GetMyMutableContextFromRoot(root), setup.robot, setup.scene.q_start
    )
    simulator.AdvanceTo(at_s)
    cloud = setup.converter.point_cloud_output_port().Eval(
        setup.converter.GetMyContextFromRoot(root)
    )
    x = plant.GetPositionsAndVelocities(plant.GetMyContextFromRoot(root))
    dut = setup.filter
    tau = setup.nominal.get_output_port().Eval(setup.nominal.GetMyContextFromRoot(root))
    return setup, np.array(cloud.xyzs()), x, np.array(tau), dut


def _median_spread(samples):
    samples = np.asarray(samples)
    return float(np.median(samples)), float(samples.min()), float(samples.max())


def _process_times(setup, xyz, x, repeats, frames):
    dut = setup.filter
    block = dut._CloudBlocks(dut._rows.Eval(dut.CreateDefaultContext()))["cloud"]
    n = setup.plant.num_positions()
    terms = RobotTerms(setup.plant, dut.engine.points).Update(
        x[:n], x[n:], dynamics=False
    )
    P = terms.P[block._k]
    cloud = PointCloud(xyz.shape[1])
    cloud.mutable_xyzs()[:] = xyz
    ours, drakes, cpu = [], [], []
    for _ in range(repeats):
        a, b, c = [], [], []
        for _ in range(frames):
            start, start_cpu = time.perf_counter(), time.thread_time()
            frame = process_cloud(xyz, setup.X_WC, setup.cloud, P, block._radii)
            a.append(time.perf_counter() - start)
            c.append(time.thread_time() - start_cpu)
            start = time.perf_counter()
            cloud.VoxelizedDownSample(setup.cloud.voxel_m, parallelize=False)
            b.append(time.perf_counter() - start)
        ours.append(np.median(a))
        drakes.append(np.median(b))
        cpu.append(np.median(c))
    return ours, drakes, cpu, frame


def _filter(plant, barriers):
    return SafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=ExponentialSchedule(rho=depth_camera.RHO),
        period_s=depth_camera.PERIOD_S,
    )


def _ticks(dut, context, ticks):
    """Wall time per tick (thread CPU time in ``_CPU``, the last call's)."""
    start, start_cpu = time.perf_counter(), time.thread_time()
    for k in range(ticks):
        context.SetTime(1.0 + k * 1e-3)
        dut.EvalUniquePeriodicDiscreteUpdate(context)
    _CPU[0] = (time.thread_time() - start_cpu) / ticks
    return (time.perf_counter() - start) / ticks


_CPU = [0.0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m ptsf_drake.examples.depth_camera_bench", description=__doc__
    )
    parser.add_argument("--at", type=float, default=1.5)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--ticks", type=int, default=200)
    args = parser.parse_args(argv)
    setup, xyz, x, tau, dut = _scene(args.at)
    finite = int(np.isfinite(xyz).all(axis=0).sum())
    ours, drakes, cpu, frame = _process_times(setup, xyz, x, args.repeats, args.frames)
    print(
        f"frame: {xyz.shape[1]} points, {finite} finite, {frame.voxels} voxels, "
        f"{len(frame.centres)} kept"
    )
    m, lo, hi = _median_spread(ours)
    print(
        f"process_cloud: median {m * 1e3:.2f} ms "
        f"(repeats {lo * 1e3:.2f}-{hi * 1e3:.2f})"
    )
    m, lo, hi = _median_spread(cpu)
    print(
        f"process_cloud, thread CPU time: median {m * 1e3:.2f} ms "
        f"(repeats {lo * 1e3:.2f}-{hi * 1e3:.2f})"
    )
    ratios = np.array(ours) / np.array(drakes)
    m, lo, hi = _median_spread(ratios)
    print(f"ratio process_cloud / VoxelizedDownSample: {m:.2f} ({lo:.2f}-{hi:.2f})")
    m, lo, hi = _median_spread(drakes)
    print(
        f"Drake VoxelizedDownSample alone: median {m * 1e3:.2f} ms "
        f"(repeats {lo * 1e3:.2f}-{hi * 1e3:.2f})"
    )
    # The filters: the cloud's, and the same obstacles as sphere rows.
    cloud_filter = _filter(setup.plant, dut.barriers)
    context = cloud_filter.CreateDefaultContext()
    cloud = PointCloud(xyz.shape[1])
    cloud.mutable_xyzs()[:] = xyz
    cloud_filter.get_point_cloud_input_port("cloud").FixValue(context, cloud)
    cloud_filter.get_cloud_time_input_port("cloud").FixValue(context, [1.0])
    cloud_filter.get_state_input_port().FixValue(context, x)
    cloud_filter.get_nominal_torque_input_port().FixValue(context, tau)
    cloud_filter.EvalUniquePeriodicDiscreteUpdate(context)  # processes the cloud
    block = cloud_filter._CloudBlocks(cloud_filter._rows.Eval(context))["cloud"]
    rows = [item for item in cloud_filter.barriers]
    same = []
    used = block.row_centres
    # (a) the identical rows: each slot's centre on its control point.
    ws_h = cloud_filter.CalcRows(1.0, x[:7], x[7:], context)[2]
    k = 0
    for item, h in zip(rows, ws_h, strict=True):
        if h < 1e5:
            same.append(
                whole_arm_barriers(
                    [SphereBarrier(center_m=used[k], radius_m=setup.cloud.grow_m)],
                    [item.point],
                    radii_m=[item.radius_m],
                )[0]
            )
            k += 1
    points = list(dict.fromkeys((item.point, item.radius_m) for item in rows))
    unique = np.unique(used, axis=0)
    pairs = whole_arm_barriers(
        [
            SphereBarrier(center_m=c, radius_m=setup.cloud.grow_m, name=f"s{j}")
            for j, c in enumerate(unique)
        ],
        [p for p, _ in points],
        radii_m=[r for _, r in points],
    )
    others = {}
    for name, barriers in (("identical rows", same), ("all pairs", pairs)):
        other = _filter(setup.plant, barriers)
        c = other.CreateDefaultContext()
        other.get_state_input_port().FixValue(c, x)
        other.get_nominal_torque_input_port().FixValue(c, tau)
        others[name] = (other, c)
    print(
        f"rows: cloud {len(rows)} ({block.status.rows} filled), identical "
        f"{len(same)}, all pairs {len(pairs)} ({len(unique)} centres x "
        f"{len(points)} points)"
    )
    times = {"cloud": [], **{name: [] for name in others}}
    cpu = {name: [] for name in times}
    for _ in range(args.repeats):
        times["cloud"].append(_ticks(cloud_filter, context, args.ticks))
        cpu["cloud"].append(_CPU[0])
        for name, (other, c) in others.items():
            times[name].append(_ticks(other, c, args.ticks))
            cpu[name].append(_CPU[0])
    for name, samples in times.items():
        m, lo, hi = _median_spread(samples)
        print(f"tick, {name}: median {m * 1e6:.0f} us ({lo * 1e6:.0f}-{hi * 1e6:.0f})")
    for name in others:
        ratios = np.array(times["cloud"]) / np.array(times[name])
        m, lo, hi = _median_spread(ratios)
        print(f"ratio cloud / {name}: {m:.2f} (repeats {lo:.2f}-{hi:.2f})")
        ratios = np.array(cpu["cloud"]) / np.array(cpu[name])
        m, lo, hi = _median_spread(ratios)
        print(f"  in thread CPU time: {m:.2f} (repeats {lo:.2f}-{hi:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
