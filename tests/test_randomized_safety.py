"""Randomized safety: 50 seeded scenarios around the paper's task.

Each case draws (from ``numpy.random.default_rng([SEED, i])``):

- a sphere "near the path": its centre is the tool's reference position
  p_d(t*) at a random t* in [0.3 T, 0.7 T] (the middle of the task, where the
  tool moves fastest) plus a random offset in a uniformly random direction,
  of length in [0, R + 0.05] m, so the path either crosses the sphere or
  passes within 5 cm of its surface; the radius R is in [0.05, 0.18] m;
- a table height z in [-0.10, -0.02] m (the goal C is at z = -0.05: a higher
  table puts the goal below the table, which the filter must refuse);
- an initial joint offset q(0) - q_d(0) in [-0.05, 0.05] rad per joint;
- the filter: PTSf (c = 1.2) in two cases of three, else ESf with rho in
  [1.5, 4].

Every case is either rejected up front (Simulator.Initialize raises
UnsafeInitialStateError because the start is inside an obstacle; the test
predicts which cases, with the DH forward kinematics of Table I, independent
of the URDF) or runs the whole 6-s task with no penetration beyond 0.5 mm of
the true tool point into either obstacle, finite torques and no QP failure.
"""

import numpy as np
import pytest

from ptsf_drake.baxter.metrics import plane_gaps, sphere_distances
from ptsf_drake.baxter.model import dh_tool_position
from ptsf_drake.baxter.scenario import PlaneSpec, Scenario, SphereSpec
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.errors import UnsafeInitialStateError
from ptsf_drake.reference import ParabolicReference

SEED = 20261213
N_CASES = 50
PENETRATION_TOLERANCE_M = 5e-4
AMBIGUOUS_M = 2e-4  # |h(0)| this small: the DH and URDF models may disagree


def draw_case(i: int) -> Scenario:
    rng = np.random.default_rng([SEED, i])
    base = Scenario()
    ref = ParabolicReference(
        q_start=base.q_start,
        q_apex=base.q_apex,
        q_goal=base.q_goal,
        duration_s=base.duration_s,
    )
    t_star = rng.uniform(0.3, 0.7) * base.duration_s
    radius = rng.uniform(0.05, 0.18)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    offset = rng.uniform(0.0, radius + 0.05) * direction
    centre = dh_tool_position(ref.Evaluate(t_star)[0]) + offset
    table_z = rng.uniform(-0.10, -0.02)
    if rng.uniform() < 2 / 3:
        filter_changes = {"filter": "ptsf"}
    else:
        filter_changes = {"filter": "esf", "rho": float(rng.uniform(1.5, 4.0))}
    return base.replace(
        spheres=[SphereSpec(center_m=centre.tolist(), radius_m=float(radius))],
        planes=[PlaneSpec(normal=[0.0, 0.0, 1.0], offset_m=float(table_z))],
        initial_offset_rad=rng.uniform(-0.05, 0.05, size=7).tolist(),
        **filter_changes,
    )


def initial_clearance(scenario: Scenario) -> float:
    """The smallest signed distance of the initial tool point to an obstacle."""
    p = dh_tool_position(
        np.asarray(scenario.q_start) + np.asarray(scenario.initial_offset_rad)
    )
    sphere = scenario.spheres[0]
    d_sphere = np.linalg.norm(p - sphere.center_m) - sphere.radius_m
    return float(min(d_sphere, p[2] - scenario.planes[0].offset_m))


def test_cases_cover_the_intended_situations():
    """The sampling is not degenerate: it has unsafe starts, spheres across the
    path, tables above the goal, and both filters."""
    cases = [draw_case(i) for i in range(N_CASES)]
    clearances = np.array([initial_clearance(c) for c in cases])
    assert 1 <= np.sum(clearances < 0) <= N_CASES // 5
    base = cases[0]
    ref = ParabolicReference(
        q_start=base.q_start,
        q_apex=base.q_apex,
        q_goal=base.q_goal,
        duration_s=base.duration_s,
    )
    path = np.array(
        [dh_tool_position(ref.Evaluate(t)[0]) for t in np.linspace(0, 6, 301)]
    )
    surface_to_path = np.array(
        [
            np.linalg.norm(path - c.spheres[0].center_m, axis=1).min()
            - c.spheres[0].radius_m
            for c in cases
        ]
    )
    assert np.all(surface_to_path <= 0.05)  # "near the path"
    assert np.sum(surface_to_path < 0) >= N_CASES // 2  # the path crosses it
    goal_z = path[-1, 2]
    assert sum(c.planes[0].offset_m > goal_z for c in cases) >= N_CASES // 5
    assert 10 <= [c.filter for c in cases].count("esf") <= 25


@pytest.mark.slow  # a 6-s random scenario (2-21 s each)
@pytest.mark.parametrize("i", range(N_CASES))
def test_random_case_is_rejected_or_safe(i):
    scenario = draw_case(i)
    clearance = initial_clearance(scenario)
    if abs(clearance) < AMBIGUOUS_M:
        pytest.skip(f"h(0) within {AMBIGUOUS_M} m of zero: model-dependent")
    if clearance < 0:
        with pytest.raises(UnsafeInitialStateError, match="h_i\\(0\\) must be > 0"):
            simulate(scenario)
        return
    log = simulate(scenario)
    worst = min(sphere_distances(log).min(), plane_gaps(log).min())
    assert worst >= -PENETRATION_TOLERANCE_M, (
        f"case {i}: penetration {-worst * 1e3:.3f} mm ({scenario.filter}, "
        f"sphere {scenario.spheres[0]}, table {scenario.planes[0].offset_m:.4f})"
    )
    assert np.all(np.isfinite(log.tau_safe)) and np.all(np.isfinite(log.q))
    assert log.qp_failures == 0
    assert np.all(log.qp_status == 0)
