"""The velocity filter's tick beside the torque filter's, on the same rows.

Baxter's arm with n_s spheres on n_p control points (n_s x n_p rows: 3 x 7 =
21 and 21 x 21 = 441 by default), the states of a straight joint-space motion
towards the paper's apex (through the sphere), the nominal pushing along it:
``v_nom`` for the velocity filter, ``v`` with ``nu_nom = 0`` for the torque
filter. Each filter's periodic update runs through the framework
(``EvalUniquePeriodicDiscreteUpdate``) on the same states, in alternating
blocks; the medians and their ratio are printed.

  python -m ptsf_drake.tools.velocity_tick [--states 200] [--repeats 5]
"""

import argparse
import time

import numpy as np

from ptsf_drake.barriers import PointBarrier, SphereBarrier
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_APEX, Q_START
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


def measure(n_spheres, n_points, n_states=200, repeats=5):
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
    solved = {"torque": 0, "velocity": 0}
    rows_solved = {"torque": 0.0, "velocity": 0.0}
    for _ in range(repeats):
        for name, system, ctx, xs in (
            ("torque", torque, t_ctx, x_torque),
            ("velocity", velocity, v_ctx, x_velocity),
        ):
            port = system.get_state_input_port()
            slices = system.diagnostics_slices()["rows_solved"]
            for k, x in enumerate(xs):
                ctx.SetTime(0.01 * k)
                port.FixValue(ctx, x)
                start = time.perf_counter()
                values = system.EvalUniquePeriodicDiscreteUpdate(ctx)
                times[name].append(time.perf_counter() - start)
                k_rows = values.get_vector(1).value()[slices][0]
                solved[name] += k_rows > 0
                rows_solved[name] += k_rows
    out = {"rows": len(barriers)}
    for name in times:
        out[f"{name}_median_us"] = 1e6 * float(np.median(times[name]))
        out[f"{name}_solved_share"] = solved[name] / (repeats * n_states)
        out[f"{name}_rows_solved_mean"] = rows_solved[name] / (repeats * n_states)
    out["ratio_velocity_to_torque"] = (
        out["velocity_median_us"] / out["torque_median_us"]
    )
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    for n_s, n_p in ((3, 7), (21, 21)):
        r = measure(n_s, n_p, args.states, args.repeats)
        print(
            f"{r['rows']:4d} rows: torque {r['torque_median_us']:7.1f} us "
            f"(QP in {100 * r['torque_solved_share']:3.0f} % of ticks, "
            f"{r['torque_rows_solved_mean']:5.1f} rows solved), "
            f"velocity {r['velocity_median_us']:7.1f} us "
            f"({100 * r['velocity_solved_share']:3.0f} %, "
            f"{r['velocity_rows_solved_mean']:5.1f} rows), "
            f"ratio {r['ratio_velocity_to_torque']:.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
