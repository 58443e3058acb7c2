"""The teleop example (ptsf_drake/examples/teleop.py): Drake's differential IK
through the velocity filter on a PD-servoed arm, Baxter and the Panda.

Short scripted paths (1.5 s, the pose moving for 1 s): the IK alone drives
the arm into the ball; with the PTSf the commanded position q_d (what the
filter certifies, integrated exactly) keeps every robot-obstacle distance
>= 0, and the measured arm, which follows q_d through its PD servo, stays
within SERVO_LAG_M of it."""

import json

import numpy as np
import pytest

from ptsf_drake.barriers.curvature import row_curvature_bounds
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.examples import teleop

SHORT = dict(duration_s=1.5, move_s=1.0, tick_samples=5)
SERVO_LAG_M = 5e-4
"""The measured arm may come this much closer than q_d: the servo lags q_d by
up to ~0.01 rad on these runs (measured: Baxter -0.02 mm, the Panda +0.6 mm
at the closest); 0.5 mm is the allowance the issue grants."""
EXACT_M = 1e-6
"""SceneGraph's distances on q_d, and the row's sphere covers being
conservative: q_d's distance is >= 0 up to round-off of the distance query."""


@pytest.fixture(scope="module", params=["baxter", "panda"])
def runs(request):
    robot = request.param
    return {m: teleop.simulate_teleop(robot, m, **SHORT) for m in ("none", "ptsf")}


def test_the_ik_alone_drives_the_arm_into_the_ball(runs):
    run = runs["none"]
    # q_d goes centimetres deep; the simulated arm is stopped by contact.
    assert run.summary["closest_distance_commanded_mm"] < -10.0
    assert run.summary["closest_distance_mm"] < 0.0


def test_ptsf_keeps_every_pair_out(runs):
    run = runs["ptsf"]
    assert run.distance_commanded_m.min() >= -EXACT_M
    assert run.distance_m.min() >= -SERVO_LAG_M
    # The filter changed the IK's command (it had work to do), and its QP
    # never failed.
    assert np.abs(run.v_cmd - run.v_nom).max() > 0.05
    assert run.summary["qp_failures"] == 0
    # The servo followed: every joint within 0.02 rad of q_d all along.
    assert np.abs(run.q - run.q_d).max() < 0.02


def test_summary_has_every_field_and_is_json(runs):
    for run in runs.values():
        s = json.loads(json.dumps(run.summary))
        for key in teleop.SUMMARY_FIELDS:
            assert key in s, key
        assert s["ik_tick_us"]["median"] > 0
    assert runs["ptsf"].summary["filter_tick_us"]["median"] > 0
    assert runs["ptsf"].summary["rows"] > 0
    assert runs["none"].summary["filter_tick_us"] is None


def test_comparison_runs_the_four_methods_with_every_field(capsys):
    rows = teleop.compare(
        "baxter", duration_s=0.4, move_s=0.3, tick_samples=2, progress=True
    )
    assert [r["method"] for r in rows] == list(teleop.METHODS)
    progress = capsys.readouterr().err.splitlines()  # a line as each starts, ends
    assert [x.split("]")[0] for x in progress if x.startswith("[")] == [
        f"[{k}/4" for k in (1, 1, 2, 2, 3, 3, 4, 4)
    ]
    for r in rows:
        assert set(teleop.SUMMARY_FIELDS) <= set(r)
    table = teleop.comparison_markdown(rows).splitlines()
    assert len(table) == 2 + len(rows)
    assert all(line.count("|") == table[0].count("|") for line in table)


def test_bad_arguments_give_clear_errors(capsys):
    with pytest.raises(ConfigurationError, match=r"robot='ur5'.*baxter, panda"):
        teleop.MakeTeleopDiagram("ur5")
    with pytest.raises(ConfigurationError, match=r"filter='cbf'.*ptsf, esf"):
        teleop.MakeTeleopDiagram("baxter", "cbf")
    with pytest.raises(ConfigurationError, match=r"objective='w'.*task, joint"):
        teleop.MakeTeleopDiagram("baxter", objective="w")
    with pytest.raises(ConfigurationError, match=r"move_s=0.*> 0"):
        teleop.MakeTeleopDiagram("baxter", move_s=0)
    with pytest.raises(ConfigurationError, match=r"duration_s=-1.*> 0"):
        teleop.simulate_teleop("baxter", duration_s=-1)
    for argv, message in (
        (["--robot", "ur5"], "invalid choice: 'ur5'"),
        (["--filter", "cbf"], "invalid choice: 'cbf'"),
        (["--duration", "-2"], "--duration=-2.0 must be a number > 0"),
        (["--duration", "nan"], "'nan' is not finite"),
        (["--compare", "--meshcat"], "--compare runs headless"),
        (["--k-vx", "0"], "--k-vx=0.0 must be a number > 0"),
        (["--acceleration-limit", "-5"], "--acceleration-limit=-5.0 must be"),
        (["--objective", "cartesian"], "invalid choice: 'cartesian'"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            teleop.main(argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err


@pytest.mark.parametrize("robot", ["baxter", "panda"])
def test_the_filter_takes_the_computed_curvature_bound(robot):
    """The example's filter has the library's default bound, one per row,
    > 0 on every row (it had its own, which under-bounded the boxes' rows)."""
    d = teleop.MakeTeleopDiagram(robot, "esf")
    lam = row_curvature_bounds(d.plant, d.barriers)
    assert len(lam) == len(d.barriers) and lam.min() > 0
    np.testing.assert_array_equal(d.filter.curvature_bounds, lam)


def test_min_jerk_path_ends_at_the_goal():
    assert teleop.min_jerk(0.0) == 0.0 and teleop.min_jerk(1.0) == 1.0
    assert teleop.min_jerk(-1.0) == 0.0 and teleop.min_jerk(2.0) == 1.0
    s = np.linspace(0, 1, 101)
    assert np.all(np.diff([teleop.min_jerk(x) for x in s]) >= 0)


def test_meshcat_run_draws_the_h_bars_and_the_sliders_hold_the_target():
    from ptsf_drake.baxter.meshcat_scene import MakeLocalMeshcat

    meshcat = MakeLocalMeshcat()
    run = teleop.simulate_teleop(
        "baxter", "ptsf", duration_s=0.3, meshcat=meshcat, tick_samples=2
    )
    for name in ("ball", "table"):
        assert meshcat.HasPath(f"/h_bars/{name}/scaled/idle")
    # The sliders start at the start pose: the target does not move.
    assert meshcat.GetSliderValue("target dx (m)") == 0.0
    assert np.abs(run.q_d - run.q_d[0]).max() < 1e-3


def test_the_qp_failures_note_says_what_the_filter_did():
    assert teleop.qp_failures_note(np.zeros(0), np.zeros(0)).startswith("none")
    note = teleop.qp_failures_note(np.array([3.43]), np.array([1.0]))
    assert "1 tick(s)" in note and "3.430" in note
    assert "1 stopped (v = 0, certified" in note and note.endswith("exactly")
    mixed = teleop.qp_failures_note(np.array([1.0, 2.0]), np.array([1.0, 3.0]))
    assert "1 relaxed" in mixed and "not every fallback is certified" in mixed


def test_a_run_reports_the_note_with_its_count(runs):
    s = runs["ptsf"].summary
    assert s["qp_failures"] == 0 and s["qp_failures_note"].startswith("none")
    assert "qp_failures_note" not in runs["none"].summary  # no filter, no QP


def test_the_default_duration_covers_every_method_s_arrival():
    """docs/velocity.md's slowest arrival (the ESf on the Panda, 4.42 s)
    fits in the default run, with the CLI's default the library's."""
    assert teleop.DURATION_S >= 4.42 + 1.0
    for function in (teleop.simulate_teleop, teleop.compare):
        assert function.__kwdefaults__["duration_s"] == teleop.DURATION_S


def test_the_closest_distances_are_measured_at_every_plant_step(runs):
    """Every 1 ms plant step is measured (not only the 2 ms log), and the
    summary's closest distances are the minima over them."""
    for run in runs.values():
        steps = np.diff(run.t_step)
        np.testing.assert_allclose(steps, teleop.PLANT_STEP_S, rtol=1e-9)
        assert run.t_step[-1] == pytest.approx(SHORT["duration_s"])
        assert len(run.distance_step_m) == len(run.t_step)
        s = run.summary
        assert s["closest_distance_mm"] == 1e3 * run.distance_step_m.min()
        assert s["closest_distance_commanded_mm"] == (
            1e3 * run.distance_commanded_step_m.min()
        )
        # The 2 ms samples are among the steps.
        assert set(np.round(run.t / teleop.PLANT_STEP_S).astype(int)) <= set(
            np.round(run.t_step / teleop.PLANT_STEP_S).astype(int)
        )


def test_the_panda_scene_has_a_convex_octahedron_and_a_floor():
    from pydrake.geometry import Box, Convex

    from ptsf_drake.examples.teleop_scene import PANDA

    shapes = {ob.name: ob.shape for ob in PANDA.obstacles}
    assert isinstance(shapes["octahedron"], Convex)
    assert shapes["octahedron"].GetConvexHull().num_vertices() == 6
    assert isinstance(shapes["floor"], Box)
    d = teleop.MakeTeleopDiagram("panda", "ptsf")
    labels = [b.label for b in d.barriers]
    for name in ("ball", "box", "octahedron", "floor"):
        assert any(label.startswith(f"{name}@") for label in labels), name
    # The filter's objective is the task-space one, on the IK's frame.
    assert d.filter.objective.frame == PANDA.end_effector


@pytest.mark.slow
def test_the_dead_beat_ik_arrives_with_the_task_space_objective():
    """K_VX = 1 on Baxter: the joint-space objective stalls the PTSf in front
    of the ball; the task-space objective arrives within 10 % of Drake's
    CollisionConstraint on the same path, with q_d clear."""
    runs = {
        objective: teleop.simulate_teleop(
            "baxter",
            "ptsf",
            k_vx=1.0,
            objective=objective,
            duration_s=4.0,
            tick_samples=2,
        )
        for objective in ("task", "joint")
    }
    drake = teleop.simulate_teleop(
        "baxter", "drake", k_vx=1.0, duration_s=4.0, tick_samples=2
    )
    t_drake = drake.summary["time_to_goal_s"]
    assert runs["joint"].summary["time_to_goal_s"] is None
    task = runs["task"]
    assert task.summary["time_to_goal_s"] <= 1.1 * t_drake
    assert task.distance_commanded_step_m.min() >= -EXACT_M
    assert task.distance_step_m.min() >= -SERVO_LAG_M


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["baxter", "panda"])
def test_tracking_margin_keeps_the_measured_arm_out(robot):
    """The scene's e_bar wired as the servo's tracking margin: the filter
    reads the measured arm (h_measured) and q_d (the rows), the arm stays out
    at every plant step while the servo is within e_bar, and q_d keeps at
    least the margin the rows carry (more clearance than without it)."""
    e_bar = np.array(teleop.robot_scene(robot).tracking_error_rad)
    path = dict(duration_s=3.5, tick_samples=5)  # the scene's own path
    run = teleop.simulate_teleop(robot, "ptsf", tracking_error_rad="scene", **path)
    bare = teleop.simulate_teleop(robot, "ptsf", **path)
    s = run.summary
    ratio = np.max(np.abs(run.q_step - run.q_d_step) / e_bar)
    assert ratio <= 1.0  # the premise held on this path (every plant step)
    assert 0.05 < s["tracking_error_ratio_max"] <= 1.0  # and at the ticks
    assert run.distance_step_m.min() >= -EXACT_M
    assert s["h_measured_min"] >= -EXACT_M and s["measured_violation_ticks"] == 0
    # The margin is spent on q_d: its closest distance grows by millimetres.
    assert run.distance_commanded_m.min() > bare.distance_commanded_m.min() + 2e-3
    assert s["filter_tick_us"]["median"] > 0  # the replay feeds both ports


def test_tracking_error_must_be_scene_none_or_positive():
    for bad in ("auto", -0.01, [0.01] * 6, float("nan")):
        with pytest.raises(ConfigurationError, match="tracking_error_rad"):
            teleop.MakeTeleopDiagram("baxter", "ptsf", tracking_error_rad=bad)


@pytest.mark.slow
def test_the_panda_is_clear_of_the_ball_on_exact_distances():
    """The measured Panda against the ball on exact distances, not SceneGraph's
    pair query (which overestimates a ball against a Mesh's hull): the ball's
    centre to each link's hull (ConvexPolytope, in the link geometry's
    frame), minus its radius, at every 5th plant step of a PTSf run."""
    from pydrake.geometry import Role
    from pydrake.math import RigidTransform

    from ptsf_drake.barriers.polytope import (
        ConvexPolytope,
        PolytopeStack,
        signed_distances,
    )

    run = teleop.simulate_teleop("panda", "ptsf", **SHORT)
    t = teleop.MakeTeleopDiagram("panda", "ptsf")
    plant, scene_graph = t.plant, t.scene_graph
    context = t.diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    sg_context = scene_graph.GetMyContextFromRoot(context)
    inspector = scene_graph.model_inspector()
    ids = inspector.GetAllGeometryIds(Role.kProximity)
    (ball,) = [g for g in ids if inspector.GetName(g) == "ball"]
    radius = inspector.GetShape(ball).radius()

    def on_robot(g):
        body = plant.GetBodyFromFrameId(inspector.GetFrameId(g))
        return body is not None and body.model_instance() == t.robot

    links = [g for g in ids if on_robot(g) and not inspector.CollisionFiltered(g, ball)]
    stack = PolytopeStack(
        [
            ConvexPolytope.FromShape(
                inspector.GetShape(g), RigidTransform(), inspector.GetConvexHull(g)
            )
            for g in links
        ]
    )
    exact, pair = [], []
    for q in run.q_step[::5]:
        plant.SetPositions(plant_context, t.robot, q)
        query = scene_graph.get_query_output_port().Eval(sg_context)
        c = query.GetPoseInWorld(ball).translation()
        x = np.array([query.GetPoseInWorld(g).inverse() @ c for g in links])
        exact.append(signed_distances(stack, x, hessian=False)[0].min() - radius)
        pair.append(
            min(query.ComputeSignedDistancePairClosestPoints(g, ball).distance
                for g in links)
        )  # fmt: skip
    exact, pair = np.array(exact), np.array(pair)
    assert exact.min() >= -EXACT_M  # clear of the ball, exactly
    assert exact.min() < 0.05  # and the run did come near it
    # At the closest approach the pair query and the exact distance agree.
    k = int(np.argmin(exact))
    assert abs(pair[k] - exact[k]) <= 1e-4
