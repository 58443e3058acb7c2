"""The Baxter study with a moving ball, and one built diagram serving many runs."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from test_visualization import _tick, animation_tracks, decode_commands, value_at

from ptsf_drake.baxter.diagram import MakeStudyDiagram, StudyDiagramCache
from ptsf_drake.baxter.metrics import moving_sphere_distances, summarize
from ptsf_drake.baxter.scenario import (
    BoxSpec,
    MovingSphereSpec,
    Scenario,
    load_scenario,
    moving_sphere_path,
    structure_of,
)
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.baxter.visualization import (
    frame_activity,
    reference_tool_path,
    write_replay,
)
from ptsf_drake.baxter.whole_arm import ARM_POINTS, point_positions
from ptsf_drake.errors import ConfigurationError, UnsafeInitialStateError
from ptsf_drake.tools import sweep

T_CROSS_S = 3.5
SPEED_M_S = 0.4
RADIUS_M = 0.05


def crossing_ball() -> MovingSphereSpec:
    """A 5-cm ball on a line along -x at 0.4 m/s, its centre 2 cm above the
    reference tool point at 3.5 s (mid-descent), gone by T."""
    p = reference_tool_path(Scenario(), 601)[round(T_CROSS_S / 6.0 * 600)]
    v = np.array([-SPEED_M_S, 0.0, 0.0])
    start = p + np.array([0.0, 0.0, 0.02]) - v * T_CROSS_S
    return MovingSphereSpec(
        radius_m=RADIUS_M, start_m=start.tolist(), velocity_m_s=v.tolist()
    )


@pytest.fixture(scope="module")
def ball_runs():
    """The nominal alone and the PTSf, with the ball and the table (no sphere)."""
    base = Scenario(spheres=[], moving_spheres=[crossing_ball()])
    return {f: simulate(base.replace(filter=f)) for f in ("none", "ptsf")}


def test_the_ptsf_dodges_a_ball_that_hits_the_nominal(ball_runs):
    """The nominal's tool goes 30 mm into the ball; the PTSf keeps it out
    (>= -0.5 mm) and still ends on the table at C (0.15 mm at T), no QP
    failure."""
    nominal = summarize(ball_runs["none"], jerk=False)
    ptsf = summarize(ball_runs["ptsf"], jerk=False)
    assert nominal["min_moving_sphere_distance_m"] < -0.02
    assert ptsf["min_moving_sphere_distance_m"] >= -5e-4
    assert ptsf["min_table_gap_m"] >= -5e-4
    assert ptsf["final_tool_error_m"] < 1e-3
    assert ptsf["qp_failures"] == 0
    # The filter acts before the crossing. Its h at tick k is of the state it
    # sees, row k + 1 of the log, and of the ball at t_k: the controller's
    # clock runs one period behind the state (diagram.py, "Timing").
    log = ball_runs["ptsf"]
    path = moving_sphere_path(log.scenario.moving_spheres[0], 6.0)
    c = path.vector_values(log.t[:-1]).T
    h = log.h[1:, log.barrier_names.index("moving_sphere0")]
    expected = np.sum((log.p_tool[1:] - c) ** 2, axis=1) - RADIUS_M**2
    np.testing.assert_allclose(h, expected, atol=1e-12)
    assert moving_sphere_distances(log).shape == (log.t.size, 1)
    assert ptsf["activation_time_s"] < T_CROSS_S
    assert ptsf["safety_margin_m"] == pytest.approx(
        min(ptsf["min_moving_sphere_distance_m"], ptsf["min_table_gap_m"])
    )


def test_the_replay_moves_the_ball_along_its_path(ball_runs, tmp_path):
    log = ball_runs["ptsf"]
    html = write_replay(log, tmp_path / "replay.html").read_text(encoding="utf-8")
    commands = decode_commands(html)
    objects = {c["path"] for c in commands if c["type"] == "set_object"}
    assert {"/ptsf/moving_sphere0/idle", "/ptsf/moving_sphere0/active"} <= objects
    track = animation_tracks(commands)[("/ptsf/moving_sphere0", ".position")]
    path = moving_sphere_path(log.scenario.moving_spheres[0], 6.0)
    assert len(track) > 300
    for f in range(0, len(track), 7):
        t = log.t[_tick(log, f)]
        np.testing.assert_allclose(track[f], path.value(t)[:, 0], atol=1e-12)
    # Shown active exactly in the frames where its row binds.
    j = log.barrier_names.index("moving_sphere0")
    active = animation_tracks(commands)[("/ptsf/moving_sphere0/active", ".visible")]
    expected = frame_activity(log.t, log.active)[:, j]
    shown = [value_at(active, f) for f in range(expected.size)]
    np.testing.assert_array_equal(shown, expected)
    assert expected.any() and not expected.all()


def test_a_waypoint_path_reaches_the_filter_with_its_derivatives():
    """The filter's motion input is (c, cdot, cddot) of the shape-preserving
    cubic through the waypoints (finite differences of its value), held at
    rest after the last one."""
    ball = MovingSphereSpec(
        radius_m=0.05,
        times_s=[0.0, 1.0, 2.5],
        positions_m=[[1.2, -0.3, 0.3], [1.0, -0.3, 0.2], [1.1, 0.0, 0.4]],
    )
    study = MakeStudyDiagram(Scenario(sim_duration_s=3.0, moving_spheres=[ball]))
    context = study.diagram.CreateDefaultContext()
    sf = study.safety_filter
    port = sf.get_motion_input_port("moving_sphere0")
    filter_context = sf.GetMyContextFromRoot(context)
    path = moving_sphere_path(ball, 3.0)
    eps = 1e-5
    for t in (0.3, 1.7, 2.2, 2.9):
        context.SetTime(t)
        motion = port.Eval(filter_context)
        c = [path.value(t + s)[:, 0] for s in (-eps, 0.0, eps)]
        np.testing.assert_allclose(motion[:3], c[1], atol=1e-14)
        if t < 2.5:
            np.testing.assert_allclose(
                motion[3:6], (c[2] - c[0]) / (2 * eps), atol=1e-8
            )
            cddot = (c[2] - 2 * c[1] + c[0]) / eps**2
            np.testing.assert_allclose(motion[6:], cddot, atol=1e-3)
        else:
            np.testing.assert_array_equal(motion[3:], np.zeros(6))
            np.testing.assert_allclose(motion[:3], [1.1, 0.0, 0.4], atol=1e-14)


def test_moving_spheres_load_from_yaml_and_are_validated(tmp_path):
    path = tmp_path / "ball.yaml"
    path.write_text(
        "moving_spheres:\n"
        "  - {radius_m: 0.05, start_m: [1.2, -0.34, 0.19],"
        " velocity_m_s: [-0.4, 0, 0]}\n"
        "  - radius_m: 0.04\n"
        "    times_s: [0, 2]\n"
        "    positions_m: [[1, 0, 0.3], [0.8, -0.2, 0.3]]\n"
    )
    sc = load_scenario(path)
    assert [m.radius_m for m in sc.moving_spheres] == [0.05, 0.04]
    assert sc.moving_spheres[1].positions_m[1] == [0.8, -0.2, 0.3]
    path.write_text("moving_spheres:\n  - {radius_m: 0.05, speed: 1}\n")
    with pytest.raises(ConfigurationError, match=r"moving_spheres\[0\] has unknown"):
        load_scenario(path)
    for spec, message in (
        (MovingSphereSpec(radius_m=0.0), r"moving_spheres\[0\].radius_m=0.0"),
        (
            MovingSphereSpec(times_s=[0.0, 1.0], positions_m=[[1, 0, 0]]),
            r"same number \(>= 2\) of waypoints",
        ),
        (
            MovingSphereSpec(times_s=[1.0, 1.0], positions_m=[[1, 0, 0]] * 2),
            "strictly increasing",
        ),
    ):
        with pytest.raises(ConfigurationError, match=message):
            Scenario(moving_spheres=[spec]).validate()


# ---- one diagram, many runs ---------------------------------------------------

SHORT = Scenario(duration_s=0.4, sim_duration_s=0.4)


def test_a_reused_diagram_gives_the_runs_of_fresh_ones():
    """Every obstacle's geometry and the initial state set in a context of
    one diagram give, bit for bit, the logs of a diagram built for them."""
    base = SHORT.replace(boxes=[BoxSpec()], moving_spheres=[crossing_ball()])
    study = MakeStudyDiagram(base)
    variant = base.replace(initial_velocity_rad_s=[0.01] * 7)
    variant.spheres[0].center_m = [0.66, -0.6, 0.05]
    variant.spheres[0].radius_m = 0.08
    variant.planes[0].offset_m = -0.06
    variant.boxes[0] = BoxSpec(
        center_m=[0.5, -0.3, 0.3], half_extents_m=[0.05, 0.1, 0.05], rpy_rad=[0, 0, 1]
    )
    variant.moving_spheres[0].radius_m = 0.07
    variant.initial_offset_rad = [0.01] * 7
    assert structure_of(variant) == structure_of(base)
    reused, fresh = simulate(variant, study=study), simulate(variant)
    assert reused.scenario is variant
    for key, value in fresh.arrays().items():
        np.testing.assert_array_equal(getattr(reused, key), value, err_msg=key)
    # The diagram's own scenario still runs as built.
    again, built = simulate(study=study), simulate(base)
    np.testing.assert_array_equal(again.q, built.q)


def test_a_context_cannot_change_the_structure():
    study = MakeStudyDiagram(SHORT)
    context = study.diagram.CreateDefaultContext()
    for change in ({"c": 1.5}, {"filter": "esf"}, {"spheres": []}):
        with pytest.raises(ConfigurationError, match="build a diagram for it"):
            study.SetScenario(context, SHORT.replace(**change))


def test_an_unsafe_set_geometry_is_refused_at_the_first_tick():
    study = MakeStudyDiagram(SHORT)
    variant = SHORT.replace()
    variant.spheres[0].center_m = [0.6, -0.7, 0.05]  # around the tool at A
    simulator = Simulator(study.diagram)
    study.SetScenario(simulator.get_mutable_context(), variant)
    with pytest.raises(UnsafeInitialStateError, match="sphere0"):
        simulator.Initialize()


def test_the_cache_builds_once_per_structure():
    cache = StudyDiagramCache(max_size=2)
    a = cache.Get(SHORT)
    moved = SHORT.replace()
    moved.spheres[0].radius_m = 0.1
    assert cache.Get(moved) is a and cache.builds == 1
    b = cache.Get(SHORT.replace(c=1.5))
    assert b is not a and cache.builds == 2
    cache.Get(SHORT.replace(rho=3.0))  # evicts the least recently used (a)
    assert cache.Get(SHORT) is not a and cache.builds == 4


def test_a_sweep_over_a_moving_ball_classifies_by_its_distance():
    """The nominal alone, with a ball whose centre passes 2 cm from the tool
    at A at t = 0.02 s (the tool has not moved yet): a 5-cm ball is a
    collision, a 1-cm one is not; the row records the closest approach."""
    p0 = reference_tool_path(SHORT, 2)[0] + [0.0, 0.0, 0.02]
    ball = MovingSphereSpec(
        radius_m=0.05,
        start_m=[p0[0] + 0.01, p0[1], p0[2]],
        velocity_m_s=[-0.5, 0.0, 0.0],
    )
    base = SHORT.replace(filter="none", spheres=[], moving_spheres=[ball])
    rows = [
        sweep.run_variant(base, {"moving_spheres.0.radius_m": r}, i)
        for i, r in enumerate((0.05, 0.01))
    ]
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert rows[0]["min_moving_sphere_distance_m"] < -0.02
    assert rows[1]["min_moving_sphere_distance_m"] > 0.0
    assert rows[0]["min_moving_sphere_distance_m"] == pytest.approx(
        rows[1]["min_moving_sphere_distance_m"] - 0.04, abs=1e-12
    )
    assert [r["outcome"] for r in rows] == ["collided", "reached"]


def test_a_sweep_measures_every_control_point_against_a_moving_ball():
    """Two control points, the tool and the forearm's w1 joint; a 5-cm ball
    sits on the forearm point and drifts 1 cm/s, far from the tool. The row's
    closest approach is the forearm's (inside the ball), so the run collided,
    though the tool alone stays clear of the ball."""
    points = [ARM_POINTS[0], ARM_POINTS[3]]
    start = SHORT.replace(filter="none", spheres=[], control_points=points)
    forearm = point_positions(simulate(start), points)[0, 1]
    ball = MovingSphereSpec(
        radius_m=0.05, start_m=forearm.tolist(), velocity_m_s=[0.01, 0.0, 0.0]
    )
    row = sweep.run_variant(start.replace(moving_spheres=[ball]), {}, 0)
    assert row["status"] == "ok", row["error"]
    assert row["min_moving_sphere_distance_m"] > 0.05  # the tool
    assert row["min_point_obstacle_distance_m"] < -0.04  # the forearm point
    assert row["outcome"] == "collided"


def test_a_sweep_with_points_and_only_a_moving_ball_measures_it():
    """No static obstacle at all: the point distances need none."""
    ball = MovingSphereSpec(
        radius_m=0.05, start_m=[1.5, 0.0, 0.0], velocity_m_s=[0.0, 0.0, 0.0]
    )
    base = SHORT.replace(
        filter="none",
        spheres=[],
        planes=[],
        control_points=[ARM_POINTS[0], ARM_POINTS[3]],
        moving_spheres=[ball],
    )
    row = sweep.run_variant(base, {}, 0)
    assert row["status"] == "ok", row["error"]
    log = simulate(base)
    expected = (
        np.linalg.norm(
            point_positions(log, base.control_points) - ball.start_m, axis=2
        ).min()
        - ball.radius_m
    )
    assert row["min_point_obstacle_distance_m"] == pytest.approx(expected, abs=1e-12)
