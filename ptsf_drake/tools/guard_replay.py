"""The guard's tick log replayed in Meshcat: the Panda and the obstacles.

  python -m ptsf_drake.tools.guard_replay --log guard.jsonl \\
      [--config models/panda_guard.yaml] [--html guard_replay.html] [--fps 50]

Reads the log (``ReadTickLog``: a crashed guard's too), draws the config's
obstacles (its spheres and boxes, grown by nothing: as the filter sees them
without the control points' radii) and plays the arm through the logged
states (those of the ticks that had a valid status) into a Meshcat
recording, saved as one standalone HTML file (``Meshcat.StaticHtml()``).
It prints the ticks, the modes and the least h of the log.
"""

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    Box,
    MeshcatVisualizer,
    MeshcatVisualizerParams,
    Rgba,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.framework import DiagramBuilder

from ptsf_drake.baxter.meshcat_scene import MakeLocalMeshcat
from ptsf_drake.bus.config import LoadGuardConfig, MakeRobotPlant
from ptsf_drake.bus.log import ReadTickLog
from ptsf_drake.config import BoxObstacle, SphereObstacle

_ROOT = Path(__file__).resolve().parents[2]
_OBSTACLE_RGBA = Rgba(0.85, 0.3, 0.2, 0.6)


def WriteGuardReplay(log_path, config_path, html_path, *, fps: float = 50.0):
    """Records the log's motion into Meshcat and saves it (module docstring);
    returns a summary dict."""
    data = ReadTickLog(log_path)
    config = LoadGuardConfig(config_path)
    meshcat = MakeLocalMeshcat()
    builder = DiagramBuilder()
    plant, scene_graph = MakeRobotPlant(config.robot, scene_graph=True, builder=builder)
    MeshcatVisualizer.AddToBuilder(
        builder, scene_graph, meshcat, MeshcatVisualizerParams(publish_period=1 / fps)
    )
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    for i, spec in enumerate(config.safety_filter.obstacles):
        path = f"/obstacles/{spec.name or i}"
        if isinstance(spec, SphereObstacle):
            meshcat.SetObject(path, Sphere(spec.radius_m), _OBSTACLE_RGBA)
            meshcat.SetTransform(path, RigidTransform(spec.center_m))
        elif isinstance(spec, BoxObstacle):
            w = 2 * np.asarray(spec.half_extents_m)
            meshcat.SetObject(path, Box(*w), _OBSTACLE_RGBA)
            meshcat.SetTransform(
                path, RigidTransform(RollPitchYaw(spec.rpy_rad), spec.center_m)
            )
    records = [r for r in data.records if r.get("q") is not None]
    meshcat.StartRecording(fps, set_visualizations_while_recording=False)
    next_t = -np.inf
    t0 = records[0]["t"] if records else 0.0
    for r in records:
        t = r["t"] - t0
        if t < next_t:
            continue
        next_t = t + 1 / fps
        context.SetTime(t)
        plant.SetPositions(plant_context, r["q"])
        diagram.ForcedPublish(context)
    meshcat.StopRecording()
    meshcat.PublishRecording()
    Path(html_path).write_text(meshcat.StaticHtml(), encoding="utf-8")
    h = data.Array("h")
    return dict(
        ticks=len(data.records),
        torn_lines=data.torn_lines,
        modes=dict(collections.Counter(r["mode"] for r in data.records)),
        min_h=float(h.min()) if h.size else None,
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
    out = WriteGuardReplay(args.log, args.config, args.html, fps=args.fps)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
