"""A scripted commander on the bus: joint waypoints, nominal torques.

  python -m ptsf_drake.tools.commander [--duration 10] [--lcm-url URL] \\
      [--status-channel PANDA_STATUS] [--nominal-channel PANDA_COMMAND_NOMINAL] \\
      [--segment-s 2.0] [--waypoints "q1 ... q7; q1 ... q7; ..."] \\
      [--mode torque|velocity] [--gains inertia|pd]

It answers every status with a gravity-free torque command
(``WaypointCommander``: a PD along the waypoints; default: the Panda's sweep
of joint 1 from -1.2 to 1.2 rad and back, through the box and the ball of
models/panda_guard.yaml). It knows nothing of the obstacles; put the guard
between it and the arm. ``--gains inertia`` (the default): the gains shaped
by the Panda's mass matrix, whose delay margin (78 ms) covers the bus's
command age; ``pd``: the diagonal PD (``PANDA_KP``, ``PANDA_KD``), whose
margin is 1.2 ms (ptsf_drake/bus/commander.py, docs/hardware.md).
"""

import argparse
import json
import math
import signal
import sys
import time

import numpy as np

from ptsf_drake.bus.commander import PANDA_Q_GOAL, PANDA_Q_START, WaypointCommander
from ptsf_drake.bus.node import OpenLcm
from ptsf_drake.bus.panda import MakePandaPlant
from ptsf_drake.cli import exit_on_error, positive_float


def _parser():
    p = argparse.ArgumentParser(
        prog="python -m ptsf_drake.tools.commander",
        description=__doc__.split("\n")[0],
    )
    p.add_argument(
        "--duration", type=positive_float, default=10.0, help="seconds (default 10)"
    )
    p.add_argument("--lcm-url", default="", help="default: UDP multicast")
    p.add_argument("--status-channel", default="PANDA_STATUS")
    p.add_argument("--nominal-channel", default="PANDA_COMMAND_NOMINAL")
    p.add_argument(
        "--segment-s",
        type=positive_float,
        default=2.0,
        help="seconds from one waypoint to the next (default 2)",
    )
    p.add_argument(
        "--waypoints",
        default=None,
        help='"q1 ... q7; q1 ... q7; ..." (rad; default: the sweep of joint 1)',
    )
    p.add_argument("--mode", choices=("torque", "velocity"), default="torque")
    p.add_argument("--gains", choices=("inertia", "pd"), default="inertia")
    return p


def _waypoints(parser, text: str) -> list[list[float]]:
    """``--waypoints``: at least two rows of 7 finite numbers, or exit 2."""
    rows = []
    for i, row in enumerate(text.split(";")):
        try:
            q = [float(x) for x in row.split()]
        except ValueError:
            parser.error(f"--waypoints: row {i} {row.strip()!r} is not numbers")
        if len(q) != 7 or not all(math.isfinite(x) for x in q):
            parser.error(
                f"--waypoints: row {i} {row.strip()!r} must be 7 finite joint "
                f"positions (rad), not {len(q)}"
            )
        rows.append(q)
    if len(rows) < 2:
        parser.error("--waypoints: give at least two rows, separated by ';'")
    return rows


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.waypoints:
        waypoints = _waypoints(parser, args.waypoints)
    else:
        waypoints = [PANDA_Q_START, PANDA_Q_GOAL, PANDA_Q_START]
    with exit_on_error(parser):
        commander = WaypointCommander(
            np.array(waypoints),
            [args.segment_s] * (len(waypoints) - 1),
            mode=args.mode,
            plant=MakePandaPlant() if args.gains == "inertia" else None,
        )
        lcm = OpenLcm(args.lcm_url)
    statuses = []
    lcm.Subscribe(args.status_channel, lambda d: statuses.append(bytes(d)))
    sent = 0
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # as Ctrl-C
    print(json.dumps({"ready": True}), flush=True)
    end = time.monotonic() + args.duration
    try:
        while time.monotonic() < end:
            lcm.HandleSubscriptions(1)
            if statuses:
                nominal = commander.OnStatus(statuses[-1])  # the newest only
                statuses.clear()
                if nominal is not None:
                    lcm.Publish(args.nominal_channel, nominal.encode())
                    sent += 1
    except KeyboardInterrupt:
        pass
    print(json.dumps({"summary": {"sent": sent}}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
