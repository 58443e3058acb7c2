"""The velocity filter's tick beside the torque filter's, on the same rows.

Baxter's arm with n_s spheres on n_p control points (n_s x n_p rows: 3 x 7 =
21 and 21 x 21 = 441 by default), the states of a straight joint-space motion
towards the paper's apex (through the sphere), the nominal pushing along it:
``v_nom`` for the velocity filter, ``v`` with ``nu_nom = 0`` for the torque
filter. Each filter's periodic update runs through the framework
(``EvalUniquePeriodicDiscreteUpdate``) on the same states, the two filters
tick by tick in turn; the medians over every tick, the
spread of the per-repeat medians and their ratio are printed, and the same
in thread CPU time (``time.thread_time``: what the tick itself used, less
sensitive to a shared machine's load than the wall time).

Examples:

  python -m ptsf_drake.tools.bench --velocity
  python -m ptsf_drake.tools.bench --velocity --repeats 5 --json velocity.json
  python -m ptsf_drake.tools.velocity_tick --sizes 3x7,21x21
"""

import argparse
import os
import time

import numpy as np

from ptsf_drake.barriers import PointBarrier, SphereBarrier
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_APEX, Q_START
from ptsf_drake.cli import make_parser, positive_int, write_json
from ptsf_drake.robot_terms import ControlPoint
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import PrescribedTimeSchedule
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


def scene(n_spheres: int, n_points: int, seed: int = 0):
    """Spheres around the arm's path (the paper's first), points on its links."""
    rng = np.random.default_rng(seed)
    points = [
        ControlPoint(FRAMES[k % len(FRAMES)], (0.0, 0.0, 0.03 * (k // len(FRAMES))))
        for k in range(n_points)
    ]
    centers = [np.array([0.70, -0.42, 0.23])]
    while len(centers) < n_spheres:
        centers.append(np.array([0.9, -0.4, 0.3]) + rng.uniform(-0.3, 0.3, 3))
    spheres = [
        SphereBarrier(center_m=c, radius_m=0.05 if i else 0.15, name=f"s{i}")
        for i, c in enumerate(centers)
    ]
    return [
        PointBarrier(barrier=s, point=p, name=f"{s.name}@{k}")
        for s in spheres
        for k, p in enumerate(points)
    ]


def _safe_rows(plant, barriers, q):
    """The rows whose h > 0 at q (a start must be safe)."""
    probe = VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25),
    )
    h = probe.CalcRows(0.0, q)[2]
    return [b for b, hi in zip(barriers, h, strict=True) if hi > 1e-3]


def measure(n_spheres, n_points, n_states=200, repeats=5) -> dict:
    """The two ticks on the scene of ``n_spheres`` x ``n_points`` rows (those
    safe at the start): medians over every tick (us), the min-max of the
    per-repeat medians, the share of ticks that call the solver and the mean
    of the rows it gets."""
    plant = MakeBaxterPlant()
    q0, q1 = np.array(Q_START), np.array(Q_APEX)
    barriers = _safe_rows(plant, scene(n_spheres, n_points), q0)
    schedule = PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25)
    torque = SafetyFilter(plant=plant, barriers=barriers, schedule=schedule)
    velocity = VelocitySafetyFilter(
        plant=plant,
        barriers=barriers,
        schedule=schedule,
        velocity_limits=(-np.full(7, 10.0), np.full(7, 10.0)),
    )
    direction = (q1 - q0) / np.linalg.norm(q1 - q0)
    states = [q0 + s * (q1 - q0) for s in np.linspace(0.0, 0.3, n_states)]
    t_ctx, v_ctx = torque.CreateDefaultContext(), velocity.CreateDefaultContext()
    torque.get_nominal_torque_input_port().FixValue(t_ctx, np.zeros(7))
    torque.get_nominal_acceleration_input_port().FixValue(t_ctx, np.zeros(7))
    velocity.get_nominal_velocity_input_port().FixValue(v_ctx, direction)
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
    out = {"rows": len(barriers), "spheres": n_spheres, "points": n_points}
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


def run(sizes=((3, 7), (21, 21)), states=200, repeats=5) -> dict:
    """Every size, in one process; the machine's load beside them."""
    start = time.perf_counter()
    runs = [measure(n_s, n_p, states, repeats) for n_s, n_p in sizes]
    return {
        "command": "python -m ptsf_drake.tools.bench --velocity",
        "states": states,
        "repeats": repeats,
        "cpus": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "runs": runs,
        "bench_seconds": time.perf_counter() - start,
    }


def format_report(res: dict) -> str:
    lines = [
        f"velocity vs torque filter tick ({res['states']} states x "
        f"{res['repeats']} repeats, load {res['load_average_1min']:.1f} on "
        f"{res['cpus']} cpus)"
    ]
    for r in res["runs"]:
        t_lo, t_hi = r["torque_median_spread_us"]
        v_lo, v_hi = r["velocity_median_spread_us"]
        lines.append(
            f"{r['rows']:4d} rows: torque {r['torque_median_us']:7.1f} us "
            f"[{t_lo:.0f}-{t_hi:.0f}] (QP in {100 * r['torque_solved_share']:3.0f} % "
            f"of ticks, {r['torque_rows_solved_mean']:5.1f} rows solved), "
            f"velocity {r['velocity_median_us']:7.1f} us [{v_lo:.0f}-{v_hi:.0f}] "
            f"({100 * r['velocity_solved_share']:3.0f} %, "
            f"{r['velocity_rows_solved_mean']:5.1f} rows), "
            f"ratio {r['ratio_velocity_to_torque']:.2f}; thread CPU time: torque "
            f"{r['torque_cpu_median_us']:.1f} us, velocity "
            f"{r['velocity_cpu_median_us']:.1f} us, ratio "
            f"{r['cpu_ratio_velocity_to_torque']:.2f}"
        )
    return "\n".join(lines)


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
        "--json", metavar="FILE", default=None, help="also write the figures here"
    )
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    res = run(args.sizes, args.states, args.repeats)
    print(format_report(res))
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
