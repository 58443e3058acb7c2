"""Scale benchmark: the filter on a whole-arm sphere model among many obstacles.

Baxter's right arm (``models/``) carries 21 collision spheres (:data:`ARM_SPHERES`,
from the shoulder to the gripper) and moves among N random sphere obstacles
and a table, for N = 0, 5, 20 and 40 (21 x 41 = 861 rows), and once more at
N = 20 with self-collision rows (``scene_barriers(self_collision=True)``).
The rows come from the scene (:func:`~ptsf_drake.scene.scene_barriers`). The
nominal, Drake's ``InverseDynamicsController`` to the paper's goal, drives the
arm through the clutter. The simulations have no contact (:func:`no_contact`):
without the filter the arm goes through the obstacles, and the distances say
how deep.

Per run it prints and writes as JSON: the rows; the rows solved (the
diagnostics' ``rows_solved`` where the filter reports it, else every row);
the filter tick's median and 90th percentile with its phases
(``SafetyFilter(record_timing=True)``, ``tick_phases_s``); the real-time
factor of the filtered and of the unfiltered loop (simulated over wall
seconds, run one after the other in the same process; their process CPU
seconds too, which another load on the machine disturbs less); the closest
SceneGraph signed distance between the robot's geometry and the obstacles,
and between the robot's own geometries, with and without the filter. It
saves a plot of the tick against the rows. Progress goes to stderr.

Obstacles are seeded (``--seed``): radius 3-6 cm, centres within 20 cm of
the arm's spheres along its way (:func:`random_obstacles`), at least 5 cm
clear of every arm sphere at the start and the goal. Spheres across one
short link (``NEAR_JOINT_PAIRS``, e.g. the upper shoulder and the upper
elbow around the s1 joint's housing) are excluded in SceneGraph's collision
filters, so neither the rows nor the distances count them.

Examples:

  python -m ptsf_drake.tools.bench --scale
  python -m ptsf_drake.tools.bench --scale --quick --output-dir /tmp/scale
  python -m ptsf_drake.tools.bench --scale --json scale.json
"""

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    CollisionFilterDeclaration,
    GeometrySet,
    HalfSpace,
    Role,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import InverseDynamicsController
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from ptsf_drake.baxter.model import AddBaxterPlantSceneGraph, AddBaxterRightArm
from ptsf_drake.baxter.outputs import stamped_dir
from ptsf_drake.baxter.scenario import Q_GOAL, Q_START, Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.cli import exit_on_error, make_parser, positive_int
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.scene import scene_barriers
from ptsf_drake.schedules import PrescribedTimeSchedule

ARM_SPHERES: dict[str, tuple[tuple[tuple[float, float, float], float], ...]] = {
    "right_upper_shoulder": (((0.0, 0.0, 0.05), 0.075), ((0.0, 0.0, 0.16), 0.075)),
    "right_lower_shoulder": (((0.0, 0.0, 0.0), 0.075), ((0.08, 0.0, 0.0), 0.07)),
    "right_upper_elbow": (
        ((0.0, 0.0, -0.03), 0.07),
        ((0.0, 0.0, 0.05), 0.065),
        ((0.0, 0.0, 0.13), 0.065),
        ((0.0, 0.0, 0.21), 0.06),
    ),
    "right_lower_elbow": (((0.0, 0.0, 0.0), 0.07), ((0.09, 0.0, 0.0), 0.065)),
    "right_upper_forearm": (
        ((0.0, 0.0, -0.03), 0.065),
        ((0.0, 0.0, 0.05), 0.06),
        ((0.0, 0.0, 0.13), 0.06),
        ((0.0, 0.0, 0.20), 0.055),
    ),
    "right_lower_forearm": (((0.0, 0.0, 0.0), 0.06), ((0.09, 0.0, 0.0), 0.055)),
    "right_wrist": (((0.0, 0.0, 0.0), 0.055), ((0.0, 0.0, 0.07), 0.05)),
    "right_hand": (
        ((0.0, 0.0, 0.06), 0.05),
        ((0.0, 0.0, 0.13), 0.045),
        ((0.0, 0.0, 0.19), 0.03),
    ),
}
"""Per link of Baxter's right arm: (centre in the link's frame (m), radius (m))
of its collision spheres, along the link's axis (the URDF's cylinders)."""

NEAR_JOINT_PAIRS = (
    ("right_upper_shoulder", "right_upper_elbow"),
    ("right_upper_elbow", "right_upper_forearm"),
    ("right_upper_forearm", "right_wrist"),
)
"""Links two apart across a short housing link: their spheres near the joint
nearly touch in many poses. Excluded like the adjacent links."""

FRICTION = CoulombFriction(0.5, 0.5)
TABLE_TOP_Z_M = -0.12
"""The table: the half space below z = -0.12 m (Baxter's base frame), under
the path (its row is a plane's, eq. 57)."""
OBSTACLE_SPREAD_M = 0.2
OBSTACLE_RADII_M = (0.03, 0.06)
START_CLEARANCE_M = 0.05
RUNS = ((0, False), (5, False), (20, False), (40, False), (20, True))
QUICK_RUNS = ((0, False), (3, True))
PERIOD_S = 1e-3
SCHEDULE = dict(T=3.0, c=4.0, mu2_max=6.25, blend=2.5)
KP, KD = 25.0, 10.0


def AddArmSpheres(plant: MultibodyPlant) -> int:
    """Registers :data:`ARM_SPHERES` as collision geometry of the arm's links
    (named ``"<link>_<k>"``); returns how many."""
    count = 0
    for link, spheres in ARM_SPHERES.items():
        body = plant.GetBodyByName(link)
        for k, (p_BQ, radius) in enumerate(spheres):
            plant.RegisterCollisionGeometry(
                body, RigidTransform(p_BQ), Sphere(radius), f"{link}_{k}", FRICTION
            )
            count += 1
    return count


def ExcludeNearJointPairs(plant: MultibodyPlant, scene_graph: SceneGraph) -> None:
    """Excludes :data:`NEAR_JOINT_PAIRS` in the scene graph's collision filters
    (of its model: ``scene_barriers`` and the distance queries see it)."""
    manager = scene_graph.collision_filter_manager()
    for a, b in NEAR_JOINT_PAIRS:
        sets = [
            GeometrySet(plant.GetCollisionGeometriesForBody(plant.GetBodyByName(x)))
            for x in (a, b)
        ]
        manager.Apply(CollisionFilterDeclaration().ExcludeBetween(*sets))


def arm_sphere_centers(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World centres (k, 3) and radii (k,) of the arm's spheres at q."""
    plant = MultibodyPlant(0.0)
    AddBaxterRightArm(plant)
    plant.Finalize()
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, np.asarray(q, dtype=float))
    centers, radii = [], []
    for link, spheres in ARM_SPHERES.items():
        X_WB = plant.GetBodyByName(link).EvalPoseInWorld(context)
        for p_BQ, radius in spheres:
            centers.append(X_WB @ np.asarray(p_BQ))
            radii.append(radius)
    return np.array(centers), np.array(radii)


def random_obstacles(count: int, seed: int) -> list[tuple[np.ndarray, float]]:
    """``count`` (centre, radius) balls on the arm's way (seeded).

    Each centre is an arm sphere's centre at a random point of the straight
    joint-space path from the start to the goal (between 15 % and 85 % of
    it), moved by up to :data:`OBSTACLE_SPREAD_M`; it is kept if the ball is
    at least :data:`START_CLEARANCE_M` clear of every arm sphere at the start
    and at the goal and above the table (rejection sampling).
    """
    rng = np.random.default_rng(seed)
    q0, q1 = np.asarray(Q_START), np.asarray(Q_GOAL)
    ends = [arm_sphere_centers(q) for q in (q0, q1)]
    path = [
        arm_sphere_centers(q0 + s * (q1 - q0))[0] for s in np.linspace(0.15, 0.85, 15)
    ]
    table_top = TABLE_TOP_Z_M
    out = []
    for _ in range(10000 * max(count, 1)):
        if len(out) == count:
            break
        on_path = path[rng.integers(len(path))]
        offset = rng.normal(size=3)
        offset *= OBSTACLE_SPREAD_M * rng.uniform() ** (1 / 3) / np.linalg.norm(offset)
        c = on_path[rng.integers(len(on_path))] + offset
        r = float(rng.uniform(*OBSTACLE_RADII_M))
        if c[2] - r < table_top + 0.01:
            continue
        gaps = [np.linalg.norm(P - c, axis=1) - R - r for P, R in ends]
        if min(g.min() for g in gaps) >= START_CLEARANCE_M:
            out.append((c, r))
    if len(out) < count:
        raise ConfigurationError(f"could not place {count} obstacles (seed {seed})")
    return out


@dataclass
class _Loop:
    diagram: Diagram
    plant: MultibodyPlant
    scene_graph: SceneGraph
    safety_filter: SafetyFilter | None
    state_log: object
    diagnostics_log: object
    rows: list


def build_loop(
    obstacles, *, self_collision: bool, filtered: bool, log_period_s: float = 0.01
) -> _Loop:
    """The arm, the table, the obstacles, the nominal and (if ``filtered``) the
    filter with the scene's rows, timing its ticks."""
    builder = DiagramBuilder()
    plant, scene_graph = AddBaxterPlantSceneGraph(builder, PERIOD_S)
    AddArmSpheres(plant)
    world = plant.world_body()
    plant.RegisterCollisionGeometry(
        world, RigidTransform([0.0, 0.0, TABLE_TOP_Z_M]), HalfSpace(), "table", FRICTION
    )
    for k, (c, r) in enumerate(obstacles):
        plant.RegisterCollisionGeometry(
            world, RigidTransform(c), Sphere(r), f"ball{k}", FRICTION
        )
    plant.Finalize()
    for index in plant.GetJointActuatorIndices():  # the torque as commanded
        plant.get_joint_actuator(index).set_effort_limit(np.inf)
    ExcludeNearJointPairs(plant, scene_graph)
    plant.SetDefaultPositions(np.asarray(Q_START))
    arm = plant.GetModelInstanceByName("baxter_right_arm")
    n = plant.num_velocities()
    rows = scene_barriers(
        plant, scene_graph, robot_instances=arm, self_collision=self_collision
    )
    controller = builder.AddSystem(
        InverseDynamicsController(
            plant,
            kp=[KP] * n,
            ki=[0.0] * n,
            kd=[KD] * n,
            has_reference_acceleration=False,
        )
    )
    goal = builder.AddSystem(ConstantVectorSource(np.concatenate([Q_GOAL, [0.0] * n])))
    state = plant.get_state_output_port()
    builder.Connect(state, controller.get_input_port_estimated_state())
    builder.Connect(goal.get_output_port(), controller.get_input_port_desired_state())
    torque = controller.get_output_port_generalized_force()
    safety_filter = diagnostics_log = None
    if filtered:
        safety_filter = builder.AddNamedSystem(
            "safety_filter",
            SafetyFilter(
                plant=plant,
                barriers=rows,
                schedule=PrescribedTimeSchedule(**SCHEDULE),
                period_s=PERIOD_S,
                record_timing=True,
            ),
        )
        builder.Connect(state, safety_filter.get_state_input_port())
        builder.Connect(torque, safety_filter.get_nominal_torque_input_port())
        builder.Connect(
            safety_filter.get_safe_torque_output_port(),
            plant.get_actuation_input_port(),
        )
        diagnostics_log = LogVectorOutput(
            safety_filter.get_diagnostics_output_port(), builder, log_period_s
        )
    else:
        builder.Connect(torque, plant.get_actuation_input_port())
    state_log = LogVectorOutput(state, builder, log_period_s)
    return _Loop(
        builder.Build(),
        plant,
        scene_graph,
        safety_filter,
        state_log,
        diagnostics_log,
        rows,
    )


def no_contact(scene_graph: SceneGraph, root_context) -> None:
    """Turns contact off in one simulation: every pair of proximity geometries
    excluded in the scene graph's context (its model, which ``scene_barriers``
    and :func:`closest_distances` read, keeps its filters). The arm then goes
    through what it hits, and the distances say how deep."""
    inspector = scene_graph.model_inspector()
    everything = GeometrySet(inspector.GetAllGeometryIds(Role.kProximity))
    context = scene_graph.GetMyMutableContextFromRoot(root_context)
    scene_graph.collision_filter_manager(context).Apply(
        CollisionFilterDeclaration().ExcludeWithin(everything)
    )


def _simulate(loop: _Loop, duration_s: float):
    """Runs the loop without contact (:func:`no_contact`); returns (context,
    wall seconds, process CPU seconds) of Initialize + AdvanceTo."""
    simulator = Simulator(loop.diagram)
    no_contact(loop.scene_graph, simulator.get_mutable_context())
    start, cpu = time.perf_counter(), time.process_time()
    simulator.Initialize()
    simulator.AdvanceTo(duration_s)
    wall = time.perf_counter() - start
    return simulator.get_context(), wall, time.process_time() - cpu


def closest_distances(loop: _Loop, context) -> dict:
    """Least SceneGraph signed distance over the logged states: robot to
    obstacle and robot to robot (pairs the collision filters keep)."""
    plant, scene_graph = loop.plant, loop.scene_graph
    inspector = scene_graph.model_inspector()
    robot = {
        g
        for g in inspector.GetAllGeometryIds(Role.kProximity)
        if plant.GetBodyFromFrameId(inspector.GetFrameId(g)).index()
        != plant.world_body().index()
    }
    q = loop.state_log.FindLog(context).data()[: plant.num_positions()].T
    probe = loop.diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(probe)
    sg_context = scene_graph.GetMyContextFromRoot(probe)
    obstacle, own = np.inf, np.inf
    for qk in q:
        plant.SetPositions(plant_context, qk)
        query = scene_graph.get_query_output_port().Eval(sg_context)
        for pair in query.ComputeSignedDistancePairwiseClosestPoints():
            if pair.id_A in robot and pair.id_B in robot:
                own = min(own, pair.distance)
            else:
                obstacle = min(obstacle, pair.distance)
    return {"robot_obstacle_m": float(obstacle), "robot_robot_m": float(own)}


def _us(x) -> dict:
    x = np.asarray(x, dtype=float) * 1e6
    if x.size == 0:
        return {"median_us": float("nan"), "p90_us": float("nan")}
    return {"median_us": float(np.median(x)), "p90_us": float(np.percentile(x, 90))}


def measure(
    n_obstacles: int,
    *,
    self_collision: bool,
    duration_s: float,
    seed: int,
    repeats: int = 1,
) -> dict:
    """One scene: the unfiltered loop, then the filtered one, ``repeats``
    times alternated. Ticks are pooled over the repeats; wall times are
    medians (each repeat's in ``*_runs``)."""
    obstacles = random_obstacles(n_obstacles, seed)
    plain = build_loop(obstacles, self_collision=self_collision, filtered=False)
    loop = build_loop(obstacles, self_collision=self_collision, filtered=True)
    sf = loop.safety_filter
    plain_runs, loop_runs, tick_runs, phase_runs = [], [], [], []
    plain_cpu, loop_cpu = [], []
    for _ in range(repeats):
        plain_context, seconds, cpu = _simulate(plain, duration_s)
        plain_runs.append(seconds)
        plain_cpu.append(cpu)
        context, seconds, cpu = _simulate(loop, duration_s)
        loop_runs.append(seconds)
        loop_cpu.append(cpu)
        filter_context = sf.GetMyContextFromRoot(context)
        tick_runs.append(sf.tick_durations_s(filter_context))
        phase_runs.append(sf.tick_phases_s(filter_context))
    ticks = np.concatenate(tick_runs)
    phases = {k: np.concatenate([p[k] for p in phase_runs]) for k in phase_runs[0]}
    plain_s, loop_s = float(np.median(plain_runs)), float(np.median(loop_runs))
    rows = len(loop.rows)
    slices = sf.diagnostics_slices()
    if "rows_solved" in slices:
        diag = loop.diagnostics_log.FindLog(context).data()
        solved = diag[slices["rows_solved"]].reshape(-1)
        rows_solved = {
            "reported": True,
            "median": float(np.median(solved)),
            "max": float(solved.max()),
        }
    else:
        rows_solved = {"reported": False, "median": float(rows), "max": float(rows)}
    spheres = sum(len(s) for s in ARM_SPHERES.values())
    return {
        "obstacles": n_obstacles,
        "self_collision": self_collision,
        "spheres": spheres,
        "rows": rows,
        "obstacle_rows": spheres * (n_obstacles + 1),
        "self_collision_rows": rows - spheres * (n_obstacles + 1),
        "rows_solved": rows_solved,
        "ticks": int(ticks.size),
        "tick": _us(ticks),
        "phases": {name: _us(values) for name, values in phases.items()},
        "fraction_qp_solved": float(np.mean(phases["qp_solve"] > 0))
        if "qp_solve" in phases and ticks.size
        else float("nan"),
        "simulated_s": duration_s,
        "repeats": repeats,
        "filtered_wall_s": loop_s,
        "unfiltered_wall_s": plain_s,
        "filtered_wall_s_runs": loop_runs,
        "unfiltered_wall_s_runs": plain_runs,
        "filtered_cpu_s": float(np.median(loop_cpu)),
        "unfiltered_cpu_s": float(np.median(plain_cpu)),
        "real_time_factor": {
            "filtered": duration_s / loop_s,
            "unfiltered": duration_s / plain_s,
        },
        "filtered_over_unfiltered": loop_s / plain_s,
        "closest_distance": {
            "filtered": closest_distances(loop, context),
            "unfiltered": closest_distances(plain, plain_context),
        },
    }


def machine() -> dict:
    import pydrake

    return {
        "python": platform.python_version(),
        "drake": getattr(pydrake, "__version__", "unknown"),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()),
    }


def paper_tick(duration_s: float) -> dict:
    """The filter tick of the paper's PTSf run (tool point, sphere and table:
    2 rows), the first ``duration_s`` simulated seconds: the yardstick of the
    21-row tick, measured in the same process."""
    log = simulate(Scenario(sim_duration_s=min(duration_s, Scenario().duration_s)))
    return {"rows": len(log.barrier_names), "tick": _us(log.tick_durations_s)}


def run_scale(
    runs=RUNS,
    *,
    duration_s: float = 2.0,
    seed: int = 1,
    repeats: int = 1,
    progress=sys.stderr,
) -> dict:
    """Every run of ``runs`` ((obstacles, self_collision) pairs); the figures."""
    out = {"machine": machine(), "seed": seed, "repeats": repeats, "runs": []}
    if progress is not None:
        print("scale: the paper's PTSf run (2 rows)...", file=progress, flush=True)
    out["paper"] = paper_tick(max(duration_s, 1.0))
    for n, self_collision in runs:
        if progress is not None:
            print(
                f"scale: {n} obstacles{', self-collision' if self_collision else ''}"
                f" ({duration_s:g} s simulated, {2 * repeats} loops)...",
                file=progress,
                flush=True,
            )
        out["runs"].append(
            measure(
                n,
                self_collision=self_collision,
                duration_s=duration_s,
                seed=seed,
                repeats=repeats,
            )
        )
    return out


def format_table(res: dict) -> str:
    head = (
        f"{'obstacles':>9} {'self':>4} {'rows':>5} {'solved':>6} "
        f"{'tick med':>9} {'p90':>8} {'terms':>7} {'rows':>7} {'qp upd':>7} "
        f"{'qp solve':>8} {'output':>7} {'RTF filt':>8} {'RTF none':>8} "
        f"{'ratio':>6} {'cpu':>6} {'closest mm':>10} {'self mm':>8} "
        f"{'no filter mm':>12}"
    )
    lines = [head, "-" * len(head)]
    for r in res["runs"]:
        ph = r["phases"]

        def phase(name, ph=ph):
            return ph[name]["median_us"] if name in ph else float("nan")

        dist = r["closest_distance"]
        lines.append(
            f"{r['obstacles']:>9} {'yes' if r['self_collision'] else 'no':>4} "
            f"{r['rows']:>5} {r['rows_solved']['median']:>6.0f} "
            f"{r['tick']['median_us']:>7.0f}us {r['tick']['p90_us']:>6.0f}us "
            f"{phase('robot_terms'):>7.0f} {phase('barrier_rows'):>7.0f} "
            f"{phase('qp_update'):>7.0f} {phase('qp_solve'):>8.0f} "
            f"{phase('output'):>7.0f} {r['real_time_factor']['filtered']:>8.2f} "
            f"{r['real_time_factor']['unfiltered']:>8.2f} "
            f"{r['filtered_over_unfiltered']:>5.1f}x "
            f"{r['filtered_cpu_s'] / r['unfiltered_cpu_s']:>5.1f}x "
            f"{dist['filtered']['robot_obstacle_m'] * 1e3:>10.1f} "
            f"{dist['filtered']['robot_robot_m'] * 1e3:>8.1f} "
            f"{min(dist['unfiltered'].values()) * 1e3:>12.1f}"
        )
    paper = res.get("paper")
    if paper is not None:
        base = next((r for r in res["runs"] if r["obstacles"] == 0), None)
        ratio = (
            f"; the {base['rows']}-row tick is "
            f"{base['tick']['median_us'] / paper['tick']['median_us']:.2f}x it"
            if base is not None
            else ""
        )
        lines.append(
            f"the paper's PTSf run ({paper['rows']} rows): tick median "
            f"{paper['tick']['median_us']:.0f}us{ratio}"
        )
    lines.append(
        "phases: median us of robot terms, rows, QP update, QP solve, output; "
        "RTF: simulated / wall seconds; ratio: filtered / unfiltered wall "
        "time (cpu: of process CPU time, less sensitive to a shared machine)"
    )
    return "\n".join(lines)


def save_plot(res: dict, path: Path, baseline: dict | None = None) -> None:
    """Tick (median, bar to p90) against rows; with ``baseline`` (an earlier
    run's figures, e.g. another version's ``scale.json``) its ticks too."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    series = [(res, "", "-")]
    if baseline is not None:
        series.append((baseline, " (baseline)", ":"))
    for figures, suffix, line in series:
        for self_collision, marker, label in (
            (False, "o", "obstacles and table"),
            (True, "s", "with self-collision"),
        ):
            runs = [r for r in figures["runs"] if r["self_collision"] == self_collision]
            if not runs:
                continue
            rows = [r["rows"] for r in runs]
            med = np.array([r["tick"]["median_us"] for r in runs]) / 1e3
            p90 = np.array([r["tick"]["p90_us"] for r in runs]) / 1e3
            ax.errorbar(
                rows,
                med,
                yerr=[np.zeros_like(med), p90 - med],
                fmt=marker + (line if len(runs) > 1 else ""),
                capsize=3,
                label=label + suffix,
            )
    if baseline is not None:
        ax.set_yscale("log")
    ax.axhline(PERIOD_S * 1e3, color="grey", ls="--", lw=1, label="control period")
    ax.set_xlabel("rows")
    ax.set_ylabel("filter tick (ms): median, bar to p90")
    ax.set_title("Whole-arm filter tick against rows (21 spheres)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def load_baseline(path: str) -> dict:
    """An earlier run's ``scale.json``, checked for what the plot reads."""
    try:
        figures = json.loads(Path(path).read_text())
        runs = figures["runs"]
        for r in runs:
            r["rows"], r["self_collision"], r["tick"]["median_us"], r["tick"]["p90_us"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ConfigurationError(
            f"--baseline {path!r} is not a scale.json of this benchmark "
            f"(runs with rows, self_collision and tick medians): {error!r}"
        ) from None
    return figures


def _parser() -> argparse.ArgumentParser:
    parser = make_parser("python -m ptsf_drake.tools.bench --scale", __doc__)
    parser.add_argument(
        "--quick",
        action="store_true",
        help="0 and 3 obstacles (self-collision on the second), 0.3 s simulated",
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulated seconds per loop (default 2, 0.3 with --quick)",
    )
    parser.add_argument("--seed", type=positive_int, default=1, help="obstacles' seed")
    parser.add_argument(
        "--repeats",
        type=positive_int,
        default=1,
        help="unfiltered and filtered loops per scene, alternated (default 1)",
    )
    parser.add_argument(
        "--json", metavar="FILE", default=None, help="also write the figures here"
    )
    parser.add_argument(
        "--output-dir",
        metavar="DIR",
        default=None,
        help="where scale.json and scale_ticks.png go (default: a new "
        "out/scale-YYYYmmdd-HHMMSS, as python -m ptsf_drake.run writes)",
    )
    parser.add_argument(
        "--baseline",
        metavar="FILE.json",
        default=None,
        help="an earlier run's scale.json (another version's) drawn in the plot too",
    )
    return parser


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    duration = args.duration or (0.3 if args.quick else 2.0)
    if not duration > 0:
        parser.error(f"--duration {duration!r} must be > 0")
    with exit_on_error(parser):
        baseline = load_baseline(args.baseline) if args.baseline else None
        res = run_scale(
            QUICK_RUNS if args.quick else RUNS,
            duration_s=duration,
            seed=args.seed,
            repeats=args.repeats,
        )
        res["command"] = "python -m ptsf_drake.tools.bench --scale " + " ".join(
            argv if argv is not None else sys.argv[1:]
        )
        print(format_table(res))
        out_dir = Path(args.output_dir) if args.output_dir else stamped_dir("scale")
        out_dir.mkdir(parents=True, exist_ok=True)
        text = json.dumps(res, indent=2) + "\n"
        (out_dir / "scale.json").write_text(text)
        if args.json:
            Path(args.json).write_text(text)
        save_plot(res, out_dir / "scale_ticks.png", baseline)
        print(f"wrote {out_dir / 'scale.json'} and {out_dir / 'scale_ticks.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
