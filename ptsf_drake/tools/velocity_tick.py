"""The velocity filter's tick beside the torque filter's, on the same rows.

Per family of rows (sphere, box, capsule, cylinder, moving sphere,
self-collision), Baxter's arm with n_s obstacles on n_p control points (n_s x
n_p rows: 3 x 7 = 21 and 21 x 21 = 441 by default; self-collision: the pairs
of 7 and of 30 points, 21 and 435 rows), the states of a straight joint-space motion
towards the paper's apex (through the sphere), the nominal pushing along it:
``v_nom`` for the velocity filter, ``v`` with ``nu_nom = 0`` for the torque
filter. Each filter's periodic update runs through the framework
(``EvalUniquePeriodicDiscreteUpdate``) on the same states, the two filters
tick by tick in turn; the medians over every tick, the
spread of the per-repeat medians and their ratio are printed, and the same
in thread CPU time (``time.thread_time``: what the tick itself used, less
sensitive to a shared machine's load than the wall time). The velocity
filter gets one explicit curvature bound for every row (``curvature_bound =
0.5``), so that its margin is part of the tick.

Then the Panda among 13 obstacles (spheres and boxes) with the rows a new
user gets from ``scene_barriers(..., distance_queries=True)`` (one SceneGraph
signed-distance row per (link geometry, obstacle), 104 rows), the velocity
filter's tick beside the ``DoDifferentialInverseKinematics`` call it filters,
timed in the same process on the same states; the tick's phases; the
SceneGraph pair queries alone (their floor); and the ticks of both filters on
closed-form rows for the same geometry (a sphere bounding each link
geometry's oriented bounding box against each obstacle).

Examples:

  python -m ptsf_drake.tools.bench --velocity
  python -m ptsf_drake.tools.bench --velocity --repeats 5 --json velocity.json
  python -m ptsf_drake.tools.velocity_tick --sizes 3x7,21x21 --families sphere,box
"""

import argparse
import os
import time

import numpy as np
from pydrake.geometry import Box, Role, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DoDifferentialInverseKinematics,
)
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
from pydrake.systems.framework import DiagramBuilder

from ptsf_drake.barriers import (
    BoxBarrier,
    CapsuleBarrier,
    CylinderBarrier,
    MovingSphereBarrier,
    PointBarrier,
    SelfCollisionBarrier,
    SphereBarrier,
)
from ptsf_drake.barriers.scene_distance import (
    SceneDistanceBarrier,
    SceneQueries,
    pair_distance,
)
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_APEX, Q_START
from ptsf_drake.bus.panda import AddPanda
from ptsf_drake.cli import make_parser, positive_int, write_json
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule
from ptsf_drake.velocity_filter import VelocitySafetyFilter

FRAMES = (
    "right_tool",
    "right_hand",
    "right_wrist",
    "right_lower_forearm",
    "right_upper_forearm",
    "right_lower_elbow",
    "right_upper_elbow",
)


FAMILIES = ("sphere", "box", "capsule", "cylinder", "moving", "self")
"""The families of rows timed (``self``: self-collision pairs)."""

CURVATURE_BOUND = 0.5
"""The velocity filter's lambda for every row (units of h per rad^2)."""


def _shape(family: str, i: int, c: np.ndarray, r: float):
    half = np.full(3, r)
    axis = np.array([0.0, 0.0, r])
    if family == "sphere":
        return SphereBarrier(center_m=c, radius_m=r, name=f"s{i}")
    if family == "box":
        return BoxBarrier(center_m=c, half_extents_m=half, name=f"b{i}")
    if family == "capsule":
        return CapsuleBarrier(
            start_m=c - axis, end_m=c + axis, radius_m=r, name=f"c{i}"
        )
    if family == "cylinder":
        return CylinderBarrier(
            start_m=c - axis, end_m=c + axis, radius_m=r, name=f"y{i}"
        )
    if family == "moving":  # its centre is the motion input's (c, 0, 0)
        return MovingSphereBarrier(radius_m=r, name=f"m{i}")
    raise ValueError(f"family={family!r} must be one of {FAMILIES}")


def scene(n_spheres: int, n_points: int, seed: int = 0, family: str = "sphere"):
    """Obstacles of ``family`` around the arm's path (the paper's sphere
    first), points on its links; for ``self``, every pair of n_points points
    (n_spheres unused). Returns (barriers, motions by port name)."""
    rng = np.random.default_rng(seed)
    if family == "self":
        k = _points_for_pairs(n_points)
        points = [
            ControlPoint(FRAMES[j % len(FRAMES)], (0.0, 0.0, 0.03 * (j // len(FRAMES))))
            for j in range(k)
        ]
        barriers = [
            SelfCollisionBarrier(point_a=a, point_b=b, radius_m=0.01, name=f"{i}|{j}")
            for i, a in enumerate(points)
            for j, b in enumerate(points)
            if i < j
        ]
        return barriers, {}
    points = [
        ControlPoint(FRAMES[k % len(FRAMES)], (0.0, 0.0, 0.03 * (k // len(FRAMES))))
        for k in range(n_points)
    ]
    centers = [np.array([0.70, -0.42, 0.23])]
    while len(centers) < n_spheres:
        centers.append(np.array([0.9, -0.4, 0.3]) + rng.uniform(-0.3, 0.3, 3))
    shapes = [_shape(family, i, c, 0.05 if i else 0.15) for i, c in enumerate(centers)]
    motions = {
        f"{s.name}_motion": np.r_[c, np.zeros(6)]
        for s, c in zip(shapes, centers, strict=True)
        if family == "moving"
    }
    barriers = [
        PointBarrier(barrier=s, point=p, name=f"{s.name}@{k}")
        for s in shapes
        for k, p in enumerate(points)
    ]
    return barriers, motions


def _points_for_pairs(n_points: int) -> int:
    """The points whose pairs are about n_points^2 / ... : 7 -> 7 (21
    pairs), 21 -> 30 (435 pairs), as the obstacle scenes' 21 and 441 rows."""
    return 7 if n_points <= 7 else 30


def _safe_rows(plant, barriers, q, motions):
    """The rows whose h > 0 at q (a start must be safe)."""
    probe = VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25),
        curvature_bound=0.0,  # h only: no margin needed
    )
    context = probe.CreateDefaultContext()
    for name, value in motions.items():
        probe.get_motion_input_port(name).FixValue(context, value)
    h = probe.CalcRows(0.0, q, context)[2]
    return [b for b, hi in zip(barriers, h, strict=True) if hi > 1e-3]


def measure(
    n_spheres, n_points, n_states=200, repeats=5, family: str = "sphere"
) -> dict:
    """The two ticks on the scene of ``n_spheres`` x ``n_points`` rows of
    ``family`` (those safe at the start): medians over every tick (us), the
    min-max of the per-repeat medians, the share of ticks that call the
    solver and the mean of the rows it gets."""
    plant = MakeBaxterPlant()
    q0, q1 = np.array(Q_START), np.array(Q_APEX)
    barriers, motions = scene(n_spheres, n_points, family=family)
    barriers = _safe_rows(plant, barriers, q0, motions)
    schedule = PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25)
    torque = SafetyFilter(plant=plant, barriers=barriers, schedule=schedule)
    velocity = VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=schedule,
        curvature_bound=CURVATURE_BOUND,
        velocity_limits=(-np.full(7, 2.0), np.full(7, 2.0)),
    )
    direction = (q1 - q0) / np.linalg.norm(q1 - q0)
    states = [q0 + s * (q1 - q0) for s in np.linspace(0.0, 0.3, n_states)]
    t_ctx, v_ctx = torque.CreateDefaultContext(), velocity.CreateDefaultContext()
    torque.get_nominal_torque_input_port().FixValue(t_ctx, np.zeros(7))
    torque.get_nominal_acceleration_input_port().FixValue(t_ctx, np.zeros(7))
    velocity.get_nominal_velocity_input_port().FixValue(v_ctx, direction)
    for name, value in motions.items():
        torque.get_motion_input_port(name).FixValue(t_ctx, value)
        velocity.get_motion_input_port(name).FixValue(v_ctx, value)
    x_torque = [np.r_[q, direction] for q in states]
    x_velocity = [np.r_[q, np.zeros(7)] for q in states]
    times = {"torque": [], "velocity": []}
    cpu = {"torque": [], "velocity": []}
    medians = {"torque": [], "velocity": []}
    solved = {"torque": 0, "velocity": 0}
    rows_solved = {"torque": 0.0, "velocity": 0.0}
    filters = (
        ("torque", torque, t_ctx, x_torque),
        ("velocity", velocity, v_ctx, x_velocity),
    )
    ports = {name: system.get_state_input_port() for name, system, _, _ in filters}
    slices = {
        name: system.diagnostics_slices()["rows_solved"]
        for name, system, _, _ in filters
    }
    for _ in range(repeats):
        blocks = {"torque": [], "velocity": []}
        for k in range(n_states):
            # Tick by tick, the two filters on the same state, in turn first:
            # the machine's load drifts alike over both.
            for name, system, ctx, xs in filters[:: 1 if k % 2 else -1]:
                ctx.SetTime(0.01 * k)
                ports[name].FixValue(ctx, xs[k])
                start, start_cpu = time.perf_counter(), time.thread_time()
                values = system.EvalUniquePeriodicDiscreteUpdate(ctx)
                blocks[name].append(time.perf_counter() - start)
                cpu[name].append(time.thread_time() - start_cpu)
                k_rows = values.get_vector(1).value()[slices[name]][0]
                solved[name] += k_rows > 0
                rows_solved[name] += k_rows
        for name, block in blocks.items():
            times[name] += block
            medians[name].append(1e6 * float(np.median(block)))
    out = {
        "family": family,
        "rows": len(barriers),
        "spheres": n_spheres,
        "points": n_points,
    }
    for name in times:
        out[f"{name}_median_us"] = 1e6 * float(np.median(times[name]))
        out[f"{name}_median_spread_us"] = [min(medians[name]), max(medians[name])]
        out[f"{name}_cpu_median_us"] = 1e6 * float(np.median(cpu[name]))
        out[f"{name}_solved_share"] = solved[name] / (repeats * n_states)
        out[f"{name}_rows_solved_mean"] = rows_solved[name] / (repeats * n_states)
    out["ratio_velocity_to_torque"] = (
        out["velocity_median_us"] / out["torque_median_us"]
    )
    out["cpu_ratio_velocity_to_torque"] = (
        out["velocity_cpu_median_us"] / out["torque_cpu_median_us"]
    )
    return out


def _sizes(text: str) -> list[tuple[int, int]]:
    """``"3x7,21x21"`` -> [(3, 7), (21, 21)]."""
    try:
        out = [tuple(int(x) for x in item.split("x")) for item in text.split(",")]
    except ValueError:
        out = []
    if not out or any(len(p) != 2 or min(p) < 1 for p in out):
        raise argparse.ArgumentTypeError(
            f"{text!r} must be spheres x points pairs, e.g. 3x7,21x21"
        )
    return out


PANDA_Q0 = np.array([0.0, -0.3, 0.0, -2.0, 0.0, 1.8, 0.8])
PANDA_OBSTACLES = 13
PANDA_LIMITS = np.full(7, 2.0)


def panda_scene(n_obstacles: int = PANDA_OBSTACLES, seed: int = 0):
    """The Panda (its link meshes, SceneGraph's convex hulls) with spheres and
    boxes around it: (plant, scene_graph, panda instance)."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    panda = AddPanda(plant)
    rng = np.random.default_rng(seed)
    friction = CoulombFriction(0.5, 0.5)
    for i in range(n_obstacles):
        c = np.array([0.5, 0.0, 0.4]) + rng.uniform(-0.35, 0.35, 3)
        shape = Sphere(0.05) if i % 2 else Box(0.1, 0.1, 0.1)
        plant.RegisterCollisionGeometry(
            plant.world_body(), RigidTransform(c), shape, f"obstacle{i}", friction
        )
    plant.Finalize()
    return plant, scene_graph, panda


def bounding_points(plant, scene_graph, robot):
    """One control point per robot geometry: the centre of its oriented
    bounding box, with the radius of the sphere that holds the box."""
    inspector = scene_graph.model_inspector()
    points = []
    for gid in inspector.GetAllGeometryIds(Role.kProximity):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(gid))
        if body.model_instance() != robot:
            continue
        obb = inspector.GetObbInGeometryFrame(gid)
        X_BO = inspector.GetPoseInFrame(gid) @ obb.pose()
        radius = float(np.linalg.norm(obb.half_width()))
        points.append(
            (ControlPoint(body.body_frame().name(), tuple(X_BO.translation())), radius)
        )
    return points


def scene_graph_rows(plant, scene_graph, robot) -> list[SceneDistanceBarrier]:
    """A SceneGraph pair-query row for every (robot geometry, obstacle) pair
    the collision filters keep: the rows this benchmark times (built
    directly: ``scene_barriers(distance_queries=True)`` refuses a link's
    hull against a Box, a pair of polytopes)."""
    inspector = scene_graph.model_inspector()
    ids = inspector.GetAllGeometryIds(Role.kProximity)

    def ours(g):
        return plant.GetBodyFromFrameId(inspector.GetFrameId(g)).model_instance()

    def name(g):  # a link's geometry names repeat across links
        return f"{inspector.GetName(inspector.GetFrameId(g))}/{inspector.GetName(g)}"

    robot_ids = [g for g in ids if ours(g) == robot]
    return [
        SceneDistanceBarrier(
            scene_graph=scene_graph,
            geometry_a=a,
            geometry_b=b,
            name=f"{inspector.GetName(b)}@{name(a)}",
        )
        for b in ids
        if ours(b) != robot
        for a in robot_ids
        if not inspector.CollisionFiltered(a, b)
    ]


def measure_panda(n_states=100, repeats=3) -> dict:
    """The Panda's velocity filter on SceneGraph distance rows beside
    ``DoDifferentialInverseKinematics`` (module docstring), in one process
    on the same states; the tick's phases; the pair queries alone; both
    filters on closed-form rows for the same geometry."""
    plant, scene_graph, panda = panda_scene(3 * PANDA_OBSTACLES)
    distance_rows = scene_graph_rows(plant, scene_graph, panda)
    closed_rows = scene_barriers(
        plant,
        scene_graph,
        robot_instances=[panda],
        control_points=bounding_points(plant, scene_graph, panda),
    )
    # The first obstacles whose closed-form rows are all safe at the start
    # (the bounding spheres are larger than the links).
    safe = {b.label for b in _safe_rows(plant, closed_rows, PANDA_Q0, {})}
    names = []
    for b in closed_rows:
        name = b.label.split("@")[0]
        if name not in names:
            names.append(name)
    kept = [
        name
        for name in names
        if all(b.label in safe for b in closed_rows if b.label.startswith(name + "@"))
    ][:PANDA_OBSTACLES]
    distance_rows = [b for b in distance_rows if b.label.split("@")[0] in kept]
    closed_rows = [b for b in closed_rows if b.label.split("@")[0] in kept]
    schedule = ExponentialSchedule(rho=4.0)
    limits = (-PANDA_LIMITS, PANDA_LIMITS)

    def velocity_filter(rows):
        return VelocitySafetyFilter(
            plant=plant,
            barriers=rows,
            schedule=schedule,
            curvature_bound=CURVATURE_BOUND,
            velocity_limits=limits,
            positions_input=True,
            record_timing=True,
        )

    systems = {
        "velocity_distance": velocity_filter(distance_rows),
        "velocity_closed_form": velocity_filter(closed_rows),
        "torque_closed_form": SafetyFilter(
            plant=plant, barriers=closed_rows, schedule=schedule
        ),
    }
    contexts = {name: system.CreateDefaultContext() for name, system in systems.items()}
    ik_context = plant.CreateDefaultContext()
    params = DifferentialInverseKinematicsParameters(7, 7)
    params.set_time_step(1e-3)
    params.set_joint_velocity_limits(limits)
    frame = plant.GetFrameByName("panda_link7")
    V_WE = np.array([0.0, 0.0, 0.0, 0.1, 0.0, -0.1])
    states = [PANDA_Q0 + s * np.ones(7) for s in np.linspace(0.0, 0.2, n_states)]
    queries = SceneQueries(plant, scene_graph)
    pairs = [(b.geometry_a, b.geometry_b) for b in distance_rows]
    times = {name: [] for name in (*systems, "diff_ik", "pair_queries")}
    for _ in range(repeats):
        v_noms = []
        for q in states:  # the IK's command at each state: the filters' v_nom
            plant.SetPositions(ik_context, q)
            start = time.perf_counter()
            result = DoDifferentialInverseKinematics(
                plant, ik_context, V_WE, frame, params
            )
            times["diff_ik"].append(time.perf_counter() - start)
            v = result.joint_velocities
            v_noms.append(np.zeros(7) if v is None else np.asarray(v).reshape(-1))
            start = time.perf_counter()
            query = queries.Update(ik_context)
            for a, b in pairs:
                pair_distance(query, a, b)
            times["pair_queries"].append(time.perf_counter() - start)
        for name, system in systems.items():
            ctx = contexts[name]
            torque = isinstance(system, SafetyFilter)
            for k, q in enumerate(states):
                ctx.SetTime(1e-3 * k)
                if torque:
                    system.get_state_input_port().FixValue(ctx, np.r_[q, v_noms[k]])
                    system.get_nominal_torque_input_port().FixValue(ctx, np.zeros(7))
                    system.get_nominal_acceleration_input_port().FixValue(
                        ctx, np.zeros(7)
                    )
                else:
                    system.get_state_input_port().FixValue(ctx, q)
                    system.get_nominal_velocity_input_port().FixValue(ctx, v_noms[k])
                start = time.perf_counter()
                system.EvalUniquePeriodicDiscreteUpdate(ctx)
                times[name].append(time.perf_counter() - start)
    medians = {name: 1e6 * float(np.median(t)) for name, t in times.items()}
    dist = systems["velocity_distance"]
    phases = dist.tick_phases_s(contexts["velocity_distance"])
    out = {
        "distance_rows": len(distance_rows),
        "closed_form_rows": len(closed_rows),
        "median_us": medians,
        "distance_tick_phases_median_us": {
            k: 1e6 * float(np.median(v)) for k, v in phases.items()
        },
        "ratio_velocity_distance_to_diff_ik": medians["velocity_distance"]
        / medians["diff_ik"],
        "ratio_pair_queries_to_diff_ik": medians["pair_queries"] / medians["diff_ik"],
        "ratio_velocity_closed_form_to_diff_ik": medians["velocity_closed_form"]
        / medians["diff_ik"],
        "ratio_velocity_to_torque_closed_form": medians["velocity_closed_form"]
        / medians["torque_closed_form"],
    }
    return out


def run(
    sizes=((3, 7), (21, 21)), states=200, repeats=5, families=FAMILIES, panda=True
) -> dict:
    """Every family and size, then the Panda, in one process; the machine's
    load beside them."""
    start = time.perf_counter()
    runs = [
        measure(n_s, n_p, states, repeats, family)
        for family in families
        for n_s, n_p in sizes
    ]
    return {
        "command": "python -m ptsf_drake.tools.bench --velocity",
        "states": states,
        "repeats": repeats,
        "cpus": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "runs": runs,
        "panda": measure_panda(max(states // 2, 1), repeats) if panda else None,
        "bench_seconds": time.perf_counter() - start,
    }


def format_report(res: dict) -> str:
    lines = [
        f"velocity vs torque filter tick ({res['states']} states x "
        f"{res['repeats']} repeats, load {res['load_average_1min']:.1f} on "
        f"{res['cpus']} cpus; medians in us, [min-max of the repeats' medians])",
        f"{'family':>9} {'rows':>5} {'torque':>18} {'velocity':>18} {'ratio':>6} "
        f"{'cpu ratio':>9}  QP share t/v, rows solved t/v",
    ]
    for r in res["runs"]:
        t_lo, t_hi = r["torque_median_spread_us"]
        v_lo, v_hi = r["velocity_median_spread_us"]
        lines.append(
            f"{r['family']:>9} {r['rows']:5d} "
            f"{r['torque_median_us']:7.1f} [{t_lo:4.0f}-{t_hi:4.0f}] "
            f"{r['velocity_median_us']:7.1f} [{v_lo:4.0f}-{v_hi:4.0f}] "
            f"{r['ratio_velocity_to_torque']:6.2f} "
            f"{r['cpu_ratio_velocity_to_torque']:9.2f}  "
            f"{100 * r['torque_solved_share']:3.0f}/"
            f"{100 * r['velocity_solved_share']:3.0f} %, "
            f"{r['torque_rows_solved_mean']:5.1f}/{r['velocity_rows_solved_mean']:5.1f}"
        )
    p = res.get("panda")
    if p:
        m = p["median_us"]
        ph = p["distance_tick_phases_median_us"]
        lines += [
            f"Panda, {p['distance_rows']} SceneGraph distance rows: velocity tick "
            f"{m['velocity_distance']:.0f} us = "
            f"{p['ratio_velocity_distance_to_diff_ik']:.1f}x "
            f"DoDifferentialInverseKinematics ({m['diff_ik']:.0f} us); the pair "
            f"queries alone {m['pair_queries']:.0f} us = "
            f"{p['ratio_pair_queries_to_diff_ik']:.1f}x",
            "  its phases: " + ", ".join(f"{k} {v:.0f}" for k, v in ph.items()) + " us",
            f"  closed-form rows for the same geometry ({p['closed_form_rows']}): "
            f"velocity {m['velocity_closed_form']:.0f} us = "
            f"{p['ratio_velocity_closed_form_to_diff_ik']:.1f}x the IK, torque "
            f"{m['torque_closed_form']:.0f} us (velocity/torque "
            f"{p['ratio_velocity_to_torque_closed_form']:.2f})",
        ]
    return "\n".join(lines)


def _families(text: str) -> list[str]:
    out = [f.strip() for f in text.split(",") if f.strip()]
    bad = [f for f in out if f not in FAMILIES]
    if not out or bad:
        raise argparse.ArgumentTypeError(
            f"{text!r} must be families among {','.join(FAMILIES)}"
        )
    return out


def _parser() -> argparse.ArgumentParser:
    parser = make_parser("python -m ptsf_drake.tools.bench --velocity", __doc__)
    parser.add_argument("--states", type=positive_int, default=200)
    parser.add_argument("--repeats", type=positive_int, default=5)
    parser.add_argument(
        "--sizes",
        type=_sizes,
        default=[(3, 7), (21, 21)],
        help="spheres x points per scene (default 3x7,21x21: 21 and 441 rows)",
    )
    parser.add_argument(
        "--families",
        type=_families,
        default=list(FAMILIES),
        help=f"families of rows (default {','.join(FAMILIES)})",
    )
    parser.add_argument(
        "--no-panda",
        action="store_true",
        help="skip the Panda's distance rows and DoDifferentialInverseKinematics",
    )
    parser.add_argument(
        "--json", metavar="FILE", default=None, help="also write the figures here"
    )
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    res = run(args.sizes, args.states, args.repeats, args.families, not args.no_panda)
    print(format_report(res))
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
