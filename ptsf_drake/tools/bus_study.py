"""The guard's fault study: each fault injected on the bus, its outcome.

  python -m ptsf_drake.tools.bus_study [--config models/panda_guard.yaml] \\
      [--margin EPS] [--duration 2.5] [--out docs/bus_faults.csv] \\
      [--mode torque|velocity]

In one process on ``memq://``, in lockstep at the config's period
(``ptsf_drake.bus.loop``: deterministic, no wall clock), the Panda sweeps
joint 1 through the box and the ball (``WaypointCommander``, 2 s) behind the
guard, once per case: no fault; the commands 1, 2, 5, 10, 20 and 40 periods
late;
statuses and commands dropped at 1 % and 10 %; all dropped in bursts of 20
and 100 ms as the hand reaches the box; the commander killed; the guard
killed; and no guard at all. Per case: the least h over every row along the
arm's motion (h < 0: a row violated), the guard's holds and skipped
statuses, the arm's watchdog ticks, the final distance to the goal.

``--mode velocity``: the guard in velocity mode (``VelocityEngine``), the
commander's velocity sweep and the arm's velocity servo (``SimArm``); h is
the same rows', and the delay paragraph's error is the safe velocity's,
``||v_k - v_{k-d}||`` (rad/s).

Delay and the margin: a command d periods late applies the acceleration
computed d periods ago, off by about ``||nu_k - nu_{k-d}||``; the rows hold
for an acceleration error up to ``margin_rad_s2`` (docs/robustness.md, item
3). The study prints that error's p99 and max along the no-fault run, so
the delay the margin covers can be read off.
"""

import argparse
import csv
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from ptsf_drake.bus.commander import PANDA_Q_GOAL, PANDA_Q_START, WaypointCommander
from ptsf_drake.bus.config import LoadGuardConfig, MakeGuardCore
from ptsf_drake.bus.loop import ArmClock, FaultyLink, RunInProcess
from ptsf_drake.bus.panda import PANDA_DRIVER_KD, MakePandaPlant
from ptsf_drake.bus.sim_arm import SimArm

_ROOT = Path(__file__).resolve().parents[2]


def _cases(period):
    burst_at = round(0.55 / period)

    def both(**kw):
        return dict(
            status_link=FaultyLink(seed=1, **kw), command_link=FaultyLink(seed=2, **kw)
        )

    return {
        "no fault": {},
        "command 1 period late": dict(command_link=FaultyLink(delay_periods=1)),
        "command 2 periods late": dict(command_link=FaultyLink(delay_periods=2)),
        "command 5 periods late": dict(command_link=FaultyLink(delay_periods=5)),
        "command 10 periods late": dict(command_link=FaultyLink(delay_periods=10)),
        "command 20 periods late": dict(command_link=FaultyLink(delay_periods=20)),
        "command 40 periods late": dict(command_link=FaultyLink(delay_periods=40)),
        "1 % dropped": both(drop=0.01),
        "10 % dropped": both(drop=0.10),
        "20 ms burst dropped": both(bursts=[(burst_at, round(0.02 / period))]),
        "100 ms burst dropped": both(bursts=[(burst_at, round(0.1 / period))]),
        "commander killed at 0.6 s": dict(commander_dies_s=0.6),
        "guard killed at 0.6 s": dict(guard_dies_s=0.6),
        "no guard": {"guarded": False},
    }


def MakeSweep(config, gains="inertia"):
    """The demo's sweep in lockstep: (arm, commander, guard core), the arm's
    and the commander's mode ``config.mode``'s; ``gains`` as in
    :func:`RunCase`."""
    mode = config.mode
    period = config.safety_filter.period_s
    arm = SimArm(MakePandaPlant(period), PANDA_Q_START, kd=PANDA_DRIVER_KD, mode=mode)
    commander = WaypointCommander(
        [PANDA_Q_START, PANDA_Q_GOAL],
        [2.0],
        plant=MakePandaPlant() if gains == "inertia" and mode == "torque" else None,
        mode=mode,
    )
    return arm, commander, MakeGuardCore(config, clock=ArmClock(arm))


def RunCase(config, duration_s, guarded=True, gains="inertia", **faults):
    """One case: (LoopResult, h along the motion, the guard's core).
    ``gains``: the commander's, ``"inertia"`` (mass-shaped, the demo's) or
    ``"pd"`` (the diagonal PD); ``config.mode`` sets the arm's and the
    commander's (velocity: the commander's velocity sweep)."""
    arm, commander, core = MakeSweep(config, gains)
    result = RunInProcess(
        arm, commander, core if guarded else None, duration_s, **faults
    )
    # h of the rows along the motion (a torque engine on the same rows).
    engine = (
        core.engine
        if config.mode == "torque"
        else MakeGuardCore(dataclasses.replace(config, mode="torque")).engine
    )
    rows = engine.BindRows()
    h = np.array([engine.CalcRows(0.0, q, np.zeros(7), rows)[2] for q in result.q[::2]])
    return result, h, core


def _delay_error(records, d, key="nu"):
    nu = np.array([r[key] for r in records if r.get(key) is not None])
    if len(nu) <= d:
        return np.nan, np.nan
    err = np.linalg.norm(nu[d:] - nu[:-d], axis=1)
    return float(np.percentile(err, 99)), float(err.max())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m ptsf_drake.tools.bus_study",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument(
        "--config",
        default=str(_ROOT / "models" / "panda_guard.yaml"),
        help="the guard's YAML (default: models/panda_guard.yaml)",
    )
    p.add_argument(
        "--margin", type=float, default=None, help="margin_rad_s2 (default: the YAML's)"
    )
    p.add_argument(
        "--duration", type=float, default=2.5, help="simulated seconds per case"
    )
    p.add_argument("--out", default=None, help="a CSV of the table")
    p.add_argument("--cases", default="all", help="'all' or names joined by ','")
    p.add_argument(
        "--commander-gains",
        choices=("inertia", "pd"),
        default="inertia",
        help="the commander's gains: mass-shaped (default, the demo's) or the PD",
    )
    p.add_argument(
        "--mode",
        choices=("torque", "velocity"),
        default=None,
        help="the guard's, the arm's and the commander's (default: the YAML's)",
    )
    args = p.parse_args(argv)
    config = LoadGuardConfig(args.config)
    if args.mode is not None:
        config.mode = args.mode
    if args.margin is not None:
        config.safety_filter.margin_rad_s2 = args.margin
    eps = config.safety_filter.margin_rad_s2
    period = config.safety_filter.period_s
    rows = []
    margin = (
        "curvature bound "
        + (
            f"{config.velocity.curvature_bound}"
            if config.velocity.curvature_bound
            else "computed for every row"
        )
        + " (margin_rad_s2 is the torque mode's)"
        if config.mode == "velocity"
        else f"margin_rad_s2 = {eps:g}"
    )
    print(f"mode {config.mode}, {margin}, period = {period * 1e3:g} ms")
    header = (
        "case",
        "min_h",
        "worst_row",
        "safe",
        "holds",
        "skipped_status",
        "arm_watchdog_ticks",
        "goal_error_rad",
        "wall_s",
    )
    print(" | ".join(header), flush=True)
    cases = _cases(period)
    names = list(cases) if args.cases == "all" else args.cases.split(",")
    for k, name in enumerate(names, 1):
        faults = cases.get(name)
        start = time.perf_counter()
        if name not in cases:
            p.error(f"--cases: unknown case {name!r}; the cases: {', '.join(cases)}")
        print(f"[{k}/{len(names)}] {name} ...", file=sys.stderr, flush=True)
        result, h, core = RunCase(
            config, args.duration, gains=args.commander_gains, **faults
        )
        worst = np.unravel_index(np.argmin(h), h.shape)[1]
        label = getattr(core.engine.barriers[worst], "label", str(worst))
        guarded = faults.get("guarded", True)
        row = (
            name,
            f"{h.min():.2e}",
            label,
            "yes" if h.min() >= -1e-4 else "NO",
            core.counters.holds if guarded else "",
            core.counters.skipped_status if guarded else "",
            result.arm.watchdog_ticks,
            f"{np.abs(result.q[-1] - PANDA_Q_GOAL).max():.3f}",
            f"{time.perf_counter() - start:.1f}",
        )
        rows.append(row)
        print(" | ".join(str(x) for x in row), flush=True)
        if name == "no fault":
            velocity = config.mode == "velocity"
            what, unit = ("v", "rad/s") if velocity else ("nu", "rad/s^2")
            for d in (1, 2, 5):
                p99, worst_err = _delay_error(
                    result.records, d, "safe" if velocity else "nu"
                )
                print(
                    f"  ||{what}_k - {what}_(k-{d})||: p99 {p99:.3g}, max "
                    f"{worst_err:.3g} {unit}"
                )
    if args.out:
        with open(args.out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
