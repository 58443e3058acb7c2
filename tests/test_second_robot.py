"""The filter on a second robot (models/arm4.urdf) through the public API.

Runs the example of docs/api.md as written (so the documentation stays
runnable), and the same diagram without the filter, and checks the physics:
the unfiltered arm drives its tool through the ball, the filtered one keeps
every guarded point outside it, above the table and inside the joint limits,
and still reaches the goal.
"""

import re
from pathlib import Path

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

import ptsf_drake as ptsf
from ptsf_drake.barriers.curvature import row_curvature_bounds

DOC = Path(__file__).resolve().parent.parent / "docs" / "api.md"


def _example_code() -> str:
    """The first Python block of docs/api.md: the wiring example."""
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)[0]


def _run(code: str) -> dict:
    namespace: dict = {}
    exec(compile(code, str(DOC), "exec"), namespace)
    return namespace


@pytest.fixture(scope="module")
def filtered():
    return _run(_example_code())


@pytest.fixture(scope="module")
def unfiltered():
    code = _example_code()
    cut = code.index("safety_filter = ptsf.AddSafetyFilter(")
    end = code.index("log = LogVectorOutput(")
    wire = (
        "builder.Connect(controller.get_output_port_generalized_force(), "
        "plant.get_actuation_input_port())\n"
    )
    return _run(code[:cut] + wire + code[end:])


def _arm4() -> MultibodyPlant:
    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    ptsf.ConfigureParser(parser)
    parser.AddModels(url="package://ptsf_drake/arm4.urdf")
    plant.Finalize()
    return plant


def test_arm4_kinematics_match_its_drawing():
    """Tool straight up at q = 0: base 0.1, links 0.2, 0.4, 0.35 and 0.12 m."""
    plant = _arm4()
    assert plant.num_velocities() == 4
    fk = ptsf.RobotTerms(plant, [ptsf.ControlPoint(frame="tool")])
    p = fk.Update(np.zeros(4), np.zeros(4), dynamics=False).points[0].p
    np.testing.assert_allclose(p, [0, 0, 0.1 + 0.2 + 0.4 + 0.35 + 0.12])
    # j2 = pi/2 pitches everything above it onto +x (rotation about +y).
    p = fk.Update([0, np.pi / 2, 0, 0], np.zeros(4), dynamics=False).points[0].p
    np.testing.assert_allclose(p, [0.4 + 0.35 + 0.12, 0, 0.3], atol=1e-12)


@pytest.mark.slow  # docs/api.md's 4-s example run (10 s)
def test_without_the_filter_the_tool_goes_through_the_ball(unfiltered):
    assert unfiltered["min_distance_m"]["tool"] < -0.05


@pytest.mark.slow  # docs/api.md's 4-s example run (10 s)
def test_with_the_filter_every_point_stays_out_and_the_goal_is_reached(filtered):
    assert min(filtered["min_distance_m"].values()) >= -5e-4
    q = filtered["q"]
    assert np.abs(q[-1] - filtered["q_goal"]).max() < 1e-3
    # Table and joint limits held at every logged state.
    fk = ptsf.RobotTerms(filtered["plant"], filtered["points"])
    z = [
        p.p[2]
        for qk in q[::10]
        for p in fk.Update(qk, np.zeros(4), dynamics=False).points
    ]
    assert min(z) >= 0.05 - 5e-4
    lo = filtered["plant"].GetPositionLowerLimits() + 0.1
    hi = filtered["plant"].GetPositionUpperLimits() - 0.1
    assert np.all(q >= lo - 1e-3) and np.all(q <= hi + 1e-3)


@pytest.mark.slow  # docs/api.md's 4-s example run
def test_rows_of_the_example_are_labelled(filtered):
    labels = [b.label for b in filtered["safety_filter"].barriers]
    assert labels[:4] == [
        "sphere@tool",
        "sphere@link4",
        "plane@tool",
        "plane@link4",
    ]
    assert labels[4:] == [
        f"j{k}:{side}" for k in range(1, 5) for side in ("lower", "upper")
    ]


def _velocity_example_code() -> str:
    """docs/api.md's velocity-filter example (the block that calls
    AddVelocitySafetyFilter)."""
    (code,) = [
        block
        for block in re.findall(r"```python\n(.*?)```", DOC.read_text(), re.S)
        if "AddVelocitySafetyFilter(" in block
    ]
    return code


@pytest.mark.slow
def test_the_velocity_example_keeps_every_point_out_and_reaches_the_goal():
    """docs/api.md's velocity filter as written: the straight joint path
    goes through the ball; with the filter every guarded point stays out of
    it at every logged state, above the table, and the arm reaches the goal."""
    run = _run(_velocity_example_code())
    assert min(run["min_distance_m"].values()) > 0.0
    # The curvature bound is the default's: computed for every row, > 0.
    lam = row_curvature_bounds(run["plant"], run["barriers"])
    assert lam.min() > 0
    np.testing.assert_array_equal(run["safety_filter"].curvature_bounds, lam)
    q = run["q"]
    fk = ptsf.RobotTerms(run["plant"], run["points"])
    z = [
        p.p[2]
        for qk in q[::10]
        for p in fk.Update(qk, np.zeros(4), dynamics=False).points
    ]
    assert min(z) > 0.05
    assert np.abs(q[-1] - run["q_goal"]).max() < 5e-3
    # Without the filter the same command drives the tool through the ball.
    tool = ptsf.RobotTerms(run["plant"], [ptsf.ControlPoint(frame="tool")])
    straight = np.linspace(run["q_start"], run["q_goal"], 200)
    depth = min(
        run["ball"].distance(tool.Update(qk, np.zeros(4), dynamics=False).points[0].p)
        for qk in straight
    )
    assert depth < -0.05
