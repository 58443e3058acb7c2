"""Whole-arm protection: guarding the tool alone lets the arm hit the obstacle.

The paper guards one point, the tool. The arm above it is not guarded: on the
paper's own scenario the tool passes beside the sphere while the hand (0.165 m
above the tool) and the wrist go through it; with the sphere raised into the
forearm's path (``FOREARM_SPHERE``) the tool never comes near it and the
filter does nothing while the wrist and the forearm go through. Guarding
several points along the arm (``ARM_POINTS``, every obstacle on every point,
one QP) keeps all of them out.

Distances are measured from the logged joint angles with the model's forward
kinematics, for every guarded point, whatever the filter guarded.

  python -m ptsf_drake.baxter.whole_arm            # both cases, a table in mm
"""

import sys
from dataclasses import dataclass

import numpy as np

from ptsf_drake.baxter.metrics import moving_sphere_centers, summarize
from ptsf_drake.baxter.model import baxter_plant
from ptsf_drake.baxter.scenario import ControlPointSpec, Scenario, SphereSpec
from ptsf_drake.baxter.simulation import SimulationLog, simulate
from ptsf_drake.cli import make_parser
from ptsf_drake.robot_terms import resolve_frame

ARM_POINTS = (
    ControlPointSpec(frame="right_tool"),
    ControlPointSpec(frame="right_hand"),
    ControlPointSpec(frame="right_wrist"),
    ControlPointSpec(frame="right_lower_forearm"),
    ControlPointSpec(frame="right_upper_forearm", p_BQ_m=[0.0, 0.0, 0.135]),
)
"""Tool, hand, wrist, forearm (its w1 joint and the middle of its upper link)."""

ARM_POINT_NAMES = ("tool", "hand", "wrist", "lower forearm", "mid forearm")

FOREARM_SPHERE = SphereSpec(center_m=[0.70, -0.45, 0.50], radius_m=0.12)
"""The paper's sphere moved 0.27 m up and 0.03 m aside and shrunk to 0.12 m:
it is on the forearm's path, far above the tool's."""


def point_positions(log: SimulationLog, points=ARM_POINTS, *, stride: int = 1):
    """World positions of the points at each logged q; shape (ticks, points, 3).

    Forward kinematics of the arm's model (``model.baxter_plant()``).
    """
    plant = baxter_plant()
    context = plant.CreateDefaultContext()
    frames = [resolve_frame(plant, p.frame) for p in points]
    offsets = [np.asarray(p.p_BQ_m, dtype=float).reshape(3, 1) for p in points]
    world = plant.world_frame()
    out = []
    for q in log.q[::stride]:
        plant.SetPositions(context, q)
        out.append(
            [
                plant.CalcPointsPositions(context, f, p_BQ, world)[:, 0]
                for f, p_BQ in zip(frames, offsets, strict=True)
            ]
        )
    return np.array(out).reshape(-1, len(points), 3)


def point_distances(
    log: SimulationLog, points=ARM_POINTS, *, obstacles=None, stride: int = 1
) -> np.ndarray:
    """Distance of each point to the nearest obstacle surface, per tick.

    Args:
        obstacles: ``Barrier`` s whose exact ``distance`` is used (default:
            the scenario's spheres).

    Computed from ``log.q`` by forward kinematics; shape (ticks, points).
    """
    pos = point_positions(log, points, stride=stride)
    if obstacles is None:
        centres = np.array([s.center_m for s in log.scenario.spheres])
        radii = np.array([s.radius_m for s in log.scenario.spheres])
        d = np.linalg.norm(pos[:, :, None, :] - centres, axis=3) - radii
        return d.min(axis=2)
    flat = pos.reshape(-1, 3)
    d = np.array([[ob.distance(p) for ob in obstacles] for p in flat])
    return d.min(axis=1).reshape(pos.shape[:2])


def point_moving_sphere_distances(
    log: SimulationLog, points=ARM_POINTS, *, stride: int = 1
) -> np.ndarray:
    """Distance of each point to the nearest moving sphere, per tick, with
    each sphere where the filter saw it at the tick; shape (ticks, points),
    inf without moving spheres."""
    pos = point_positions(log, points, stride=stride)
    spheres = log.scenario.moving_spheres
    if not spheres:
        return np.full(pos.shape[:2], np.inf)
    centers = moving_sphere_centers(log)[:, ::stride]  # (spheres, ticks, 3)
    radii = np.array([m.radius_m for m in spheres])
    d = np.linalg.norm(pos[None] - centers[:, :, None, :], axis=3)
    return (d - radii[:, None, None]).min(axis=0)


@dataclass
class Case:
    """One obstacle layout run with the tool guarded, then the arm guarded."""

    name: str
    scenario: Scenario

    def run(self, guarded_points) -> tuple[SimulationLog, dict]:
        log = simulate(self.scenario.replace(control_points=list(guarded_points)))
        return log, summarize(log)


def cases(filter_name: str = "ptsf") -> list[Case]:
    base = Scenario(filter=filter_name)
    return [
        Case("paper scenario", base),
        Case("sphere in the forearm's path", base.replace(spheres=[FOREARM_SPHERE])),
    ]


def _main(argv=None) -> int:
    parser = make_parser("python -m ptsf_drake.baxter.whole_arm", __doc__)
    parser.add_argument("--filter", choices=("ptsf", "esf"), default="ptsf")
    args = parser.parse_args(argv)
    header = "".join(f"{n:>15}" for n in ARM_POINT_NAMES)
    for case in cases(args.filter):
        print(f"{case.name} ({args.filter}): min distance to the sphere, mm")
        print(f"  {'guarded':<12}{header}{'gap at T':>12}{'tool err':>10}")
        for label, guarded in (
            ("tool only", ARM_POINTS[:1]),
            ("whole arm", ARM_POINTS),
        ):
            log, summary = case.run(guarded)
            d = point_distances(log).min(axis=0) * 1e3
            cells = "".join(f"{x:15.2f}" for x in d)
            print(
                f"  {label:<12}{cells}{summary['final_table_gap_m'] * 1e3:12.2f}"
                f"{summary['final_tool_error_m'] * 1e3:10.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(_main())
