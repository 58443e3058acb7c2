"""The guard's tick log replayed in Meshcat, as the study's runs are.

  python -m ptsf_drake.tools.guard_replay --log guard.jsonl \\
      [--config models/panda_guard.yaml] [--html guard_replay.html] [--fps 50]

Reads the log (``ReadTickLog``: a crashed guard's too), turns the ticks that
had a valid status (modes ``filter`` and ``hold``) into a
:class:`~ptsf_drake.baxter.replay.ReplayLog` (:func:`GuardReplayLog`) and
plays it through the study's replay (``write_replay``) on the config's
robot: the config's obstacles (as the filter sees them, not grown by the
control points' radii), orange while one of their rows binds, one h bar per
obstacle (the least h of its rows, full at the first tick's), the last
control point and its path, a sign naming the schedule. The recording is
saved as one standalone HTML file (``Meshcat.StaticHtml()``). It prints the
ticks, the modes and the least h of the log.
"""

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

from ptsf_drake.baxter.meshcat_scene import shape_of_barrier
from ptsf_drake.baxter.replay import ReplayLog, write_replay
from ptsf_drake.baxter.scenario import config_obstacles, method_label
from ptsf_drake.bus.config import GuardConfig, LoadGuardConfig, MakeRobotPlant
from ptsf_drake.bus.guard import MODE_FILTER, MODE_HOLD
from ptsf_drake.bus.log import GuardLogData, ReadTickLog
from ptsf_drake.config import Esf
from ptsf_drake.drake_warnings import PANDA_MISSING_MTL, PANDA_MJCF, expected_warnings
from ptsf_drake.errors import ConfigurationError, PtsfError

_ROOT = Path(__file__).resolve().parents[2]
ACTIVE_H = 1e-3
"""Without a logged ``active``, a row is drawn binding while h <= this."""
_EYE_OFFSET_M = np.array([2.2, -0.6, 1.0])
"""The default camera's eye from its target (the study's, a little farther)."""


def _signature(config: GuardConfig) -> str:
    s = config.safety_filter.schedule
    if isinstance(s, Esf):
        return f"guard, {method_label('esf', rho=s.rho)}"
    return f"guard, {method_label('ptsf', c=s.c)}"


def GuardReplayLog(
    data: GuardLogData,
    config: GuardConfig,
    *,
    where: str = "the guard log",
    active_h: float = ACTIVE_H,
) -> ReplayLog:
    """The ticks of ``data`` with a valid status as a ``ReplayLog`` of
    ``config``'s robot and obstacles.

    t is the records' ``t`` from the first such tick; h and the activity are
    those of the rows ``<obstacle>@<point>`` of the header's ``rows`` (the
    joint limits' rows get no bar); a row binds where the record's ``active``
    says so or, without one, while h <= ``active_h``.

    Raises:
        ConfigurationError: no tick with a valid status, a config whose robot
            or obstacles are not the log's (``where`` names the log).
    """
    logged = data.header.get("robot")
    if logged is not None and logged != config.robot:
        raise ConfigurationError(
            f"{where} was written for robot={logged!r}, the config's is "
            f"robot={config.robot!r}"
        )
    records = [
        r
        for r in data.records
        if r.get("mode") in (MODE_FILTER, MODE_HOLD)
        and r.get("q") is not None
        and r.get("t") is not None
    ]
    if not records:
        raise ConfigurationError(
            f"{where} has no tick with a valid status (mode filter or hold)"
        )
    t = np.array([r["t"] for r in records], dtype=float)
    if np.any(np.diff(t) < 0):
        raise ConfigurationError(f"{where}: the ticks' t must not decrease")
    plant, _ = MakeRobotPlant(config.robot)
    q = np.array([r["q"] for r in records], dtype=float)
    if q.shape[1] != plant.num_positions():
        raise ConfigurationError(
            f"{where} logs {q.shape[1]} positions, robot={config.robot!r} "
            f"has {plant.num_positions()}"
        )
    rows = list(data.header.get("rows") or [])
    obstacles = config_obstacles(config.safety_filter.obstacles)
    names = [o.name for o in obstacles]
    columns = [i for i, row in enumerate(rows) if "@" in row]
    for i in columns:
        if shape_of_barrier(rows[i]) not in names:
            raise ConfigurationError(
                f"{where}: row {rows[i]!r} names no obstacle of the config "
                f"(obstacles: {', '.join(names) or 'none'})"
            )
    h = np.full((t.size, len(columns)), np.nan)
    active = np.zeros((t.size, len(columns)), dtype=bool)
    for k, r in enumerate(records):
        if r.get("h") is None:
            continue
        if len(r["h"]) != len(rows):
            raise ConfigurationError(
                f"{where}: a tick logs {len(r['h'])} h for the header's "
                f"{len(rows)} rows"
            )
        h[k] = np.array(r["h"], dtype=float)[columns]
        if r.get("active") is not None:
            active[k] = np.array(r["active"], dtype=bool)[columns]
        else:
            active[k] = h[k] <= active_h
    points = [o.geometry()[1].translation() for o in obstacles]
    p_tool = None
    if config.safety_filter.control_points:
        cp = config.safety_filter.control_points[-1]
        frame = plant.GetFrameByName(cp.frame)
        context = plant.CreateDefaultContext()
        world = plant.world_frame()
        p_BQ = np.reshape(np.asarray(cp.p_BQ_m, dtype=float), (3, 1))
        p_tool = np.empty((t.size, 3))
        for k in range(t.size):
            plant.SetPositions(context, q[k])
            p_tool[k] = plant.CalcPointsPositions(context, frame, p_BQ, world)[:, 0]
        points += [p_tool.min(axis=0), p_tool.max(axis=0)]
    points = np.array(points) if points else np.zeros((1, 3))
    target = 0.5 * (points.min(axis=0) + points.max(axis=0))
    return ReplayLog(
        t=t - t[0],
        q=q,
        h=h,
        active=active,
        barrier_names=[rows[i] for i in columns],
        obstacles=obstacles,
        camera=(target, target + _EYE_OFFSET_M),
        label=_signature(config),
        p_tool=p_tool,
    )


def WriteGuardReplay(log_path, config_path, html_path, *, fps: float = 50.0) -> dict:
    """Replays the log at ``log_path`` into ``html_path`` (module docstring);
    returns a summary dict (ticks, torn_lines, modes, min_h, summary, html)."""
    data = ReadTickLog(log_path)
    config = LoadGuardConfig(config_path)
    log = GuardReplayLog(data, config, where=f"guard log {str(log_path)!r}")
    with expected_warnings(*PANDA_MJCF, *PANDA_MISSING_MTL):
        write_replay(
            log,
            html_path,
            frames_per_second=fps,
            add_robot=lambda builder: MakeRobotPlant(
                config.robot, scene_graph=True, builder=builder
            ),
        )
    h = data.Array("h")
    return dict(
        ticks=len(data.records),
        torn_lines=data.torn_lines,
        modes=dict(collections.Counter(r["mode"] for r in data.records)),
        min_h=float(np.nanmin(h)) if h.size else None,
        summary=data.summary,
        html=str(html_path),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ptsf_drake.tools.guard_replay")
    p.add_argument("--log", required=True)
    p.add_argument("--config", default=str(_ROOT / "models" / "panda_guard.yaml"))
    p.add_argument("--html", default="guard_replay.html")
    p.add_argument("--fps", type=float, default=50.0)
    args = p.parse_args(argv)
    try:
        out = WriteGuardReplay(args.log, args.config, args.html, fps=args.fps)
    except PtsfError as e:
        print(f"guard_replay: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
