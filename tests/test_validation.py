"""Bad input gets a clear error naming the value (library) and exit status 2
with one line and no traceback (CLI)."""

import math
import subprocess
import sys

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from ptsf_drake.barriers import PlaneBarrier, PointBarrier, SphereBarrier
from ptsf_drake.baxter.diagram import MakeStudyDiagram
from ptsf_drake.baxter.model import MakeBaxterPlant
from ptsf_drake.baxter.scenario import (
    OBSTACLE_KINDS,
    BoxSpec,
    CapsuleSpec,
    ControlPointSpec,
    CylinderSpec,
    PlaneSpec,
    Scenario,
    SphereSpec,
    load_scenario,
    scenario_obstacles,
)
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.run import main
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule

# ---- the scenario ---------------------------------------------------------

BAD_SCENARIOS = [
    ({"duration_s": 0.0}, r"duration_s=0.0 must be > 0"),
    ({"duration_s": -6.0}, r"duration_s=-6.0 must be"),
    ({"c": 0.0}, r"c=0.0 must be > 0"),
    ({"c": -1.2}, r"c=-1.2 must be"),
    ({"mu2_max": 0.5}, r"mu2_max=0.5 must be >= 1"),
    ({"mu2_blend": 20.0}, r"mu2_blend=20.0 must be .*in \[0, 2 \(mu2_max - 1\)\]"),
    ({"filter": "esf", "rho": 0.0}, r"rho=0.0 must be > 0"),
    ({"filter": "esf", "rho": math.inf}, r"rho=inf must be a finite number"),
    ({"c": math.nan}, r"c=nan must be a finite number"),
    ({"nominal_k": True}, r"nominal_k=True must be a finite number"),
    ({"c": "1.2"}, r"c='1.2' must be a finite number"),
    ({"control_period_s": 0.0}, r"control_period_s=0.0 must be > 0"),
    ({"control_period_s": 7.0}, r"control_period_s=7.0 must be shorter than "),
    ({"time_step_s": 2e-3}, r"time_step_s=0.002 must not exceed control_period_s"),
    ({"sim_duration_s": -1.0}, r"sim_duration_s=-1.0 must be"),
    ({"filter": "cbf"}, r"filter='cbf' is unknown; allowed: ptsf, esf, none"),
    (
        {"spheres": [SphereSpec(radius_m=0.0)]},
        r"spheres\[0\].radius_m=0.0 must be .*> 0",
    ),
    ({"spheres": [SphereSpec(radius_m=-0.1)]}, r"spheres\[0\].radius_m=-0.1"),
    (
        {"spheres": [SphereSpec(center_m=[0.7, math.nan, 0.2])]},
        r"spheres\[0\].center_m=\[0.7, nan, 0.2\] must be 3 finite numbers",
    ),
    (
        {"planes": [PlaneSpec(normal=[0.0, 0.0, 0.0])]},
        r"planes\[0\].normal=.* non-zero",
    ),
    ({"planes": [PlaneSpec(offset_m=math.inf)]}, r"planes\[0\].offset_m=inf must be"),
    ({"initial_offset_rad": [0.0] * 6}, r"initial_offset_rad=.* must be 7 finite"),
    ({"q_goal": [math.nan] * 7}, r"q_goal=.* must be 7 finite numbers"),
    ({"velocity_noise_std_rad_s": -0.01}, r"velocity_noise_std_rad_s=-0.01 .*>= 0"),
    ({"noise_seed": -1}, r"noise_seed=-1 must be an integer in \[0, 2\^63\)"),
    ({"controller_damping_scale": -1.0}, r"controller_damping_scale=-1.0 .*>= 0"),
    ({"payload_kg": math.nan}, r"payload_kg=nan must be a finite number"),
    ({"torque_saturation": 1}, r"torque_saturation=1 must be true or false"),
    ({"control_points": [ControlPointSpec(frame="")]}, r"control_points\[0\].frame=''"),
    ({"boxes": [BoxSpec(smoothing_m=0.5)]}, r"boxes\[0\]: smoothing_m=0.5 must be"),
    (
        {"boxes": [BoxSpec(half_extents_m=[0.1, 0.1])]},
        r"boxes\[0\]: half_extents_m=\[0.1, 0.1\] must be 3 finite numbers",
    ),
    (
        {"capsules": [CapsuleSpec(end_m=[0.7, -0.4, 0.0])]},
        r"capsules\[0\]: start_m=.* and end_m=.* must differ",
    ),
    ({"cylinders": [CylinderSpec(radius_m=0.0)]}, r"cylinders\[0\]: radius_m=0.0"),
    (
        {"spheres": [], "planes": [], "boxes": [BoxSpec()], "control_points": []},
        r"control_points must not be empty",
    ),
]


@pytest.mark.parametrize(("changes", "message"), BAD_SCENARIOS)
def test_bad_scenario_is_refused_naming_the_value(changes, message):
    with pytest.raises(ConfigurationError, match=message):
        Scenario(**changes).validate()
    with pytest.raises(ValueError, match=message):  # also from the builder
        MakeStudyDiagram(Scenario(**changes))


@pytest.mark.parametrize(
    "changes",
    [
        {"filter": "ptsf", "rho": -1.0},
        {"filter": "esf", "c": -1.0},
        {"filter": "none", "rho": 0.0, "c": 0.0},
    ],
)
def test_a_gain_the_filter_does_not_use_is_not_checked(changes):
    assert Scenario(**changes).validate().filter == changes["filter"]


def test_the_default_scenario_is_valid():
    assert Scenario().validate() == Scenario()


# ---- library objects ------------------------------------------------------


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: PrescribedTimeSchedule(T=0.0, c=1.2, mu2_max=6.25), r"T=0.0"),
        (lambda: PrescribedTimeSchedule(T=6.0, c=-1.0, mu2_max=6.25), r"c=-1.0"),
        (lambda: PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=0.9), r"mu2_max=0.9"),
        (lambda: PrescribedTimeSchedule(T=math.nan, c=1.2, mu2_max=2), r"T=nan"),
        (lambda: ExponentialSchedule(rho=0.0), r"rho=0.0 must be finite and > 0"),
        (lambda: SphereBarrier(center_m=[0, 0, 0], radius_m=0.0), r"radius_m=0.0"),
        (lambda: SphereBarrier(center_m=[0, 0], radius_m=0.1), r"center_m=\[0, 0\]"),
        (lambda: PlaneBarrier(normal=[0, 0, 0], offset_m=0.0), r"normal=.*non-zero"),
    ],
)
def test_bad_library_parameters_raise_value_error(make, message):
    with pytest.raises(ValueError, match=message):
        make()


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _table_filter(plant, **kwargs):
    barrier = PointBarrier(
        barrier=PlaneBarrier(offset_m=-0.05, name="table"),
        point=ControlPoint(frame="right_tool"),
    )
    args = dict(
        plant=plant,
        barriers=[barrier],
        schedule=PrescribedTimeSchedule(T=6.0, c=1.2, mu2_max=6.25),
    )
    args.update(kwargs)
    return SafetyFilter(**args)


@pytest.mark.parametrize(
    ("period", "message"),
    [
        (0.0, r"period_s=0.0 must be > 0"),
        (-1e-3, r"period_s=-0.001 must be > 0"),
        (6.0, r"period_s=6.0 must be shorter than T=6.0"),
        (math.nan, r"period_s=nan must be a number"),
    ],
)
def test_filter_refuses_bad_control_period(plant, period, message):
    with pytest.raises(ConfigurationError, match=message):
        _table_filter(plant, period_s=period)


def test_filter_refuses_a_schedule_of_the_wrong_type(plant):
    with pytest.raises(TypeError, match=r"schedule=1\.2 must be a GainSchedule"):
        _table_filter(plant, schedule=1.2)


def test_barrier_frame_not_in_the_plant(plant):
    bad = PointBarrier(
        barrier=PlaneBarrier(offset_m=-0.05), point=ControlPoint(frame="gripper")
    )
    with pytest.raises(ConfigurationError, match="frame='gripper' is not a frame"):
        _table_filter(plant, barriers=[bad])
    # In a scenario it is refused for every filter, also 'none'.
    for name in ("ptsf", "none"):
        scenario = Scenario(
            filter=name, control_points=[ControlPointSpec(frame="gripper")]
        )
        with pytest.raises(ConfigurationError, match=r"control_points\[0\]: frame="):
            MakeStudyDiagram(scenario)


# ---- the initial state ----------------------------------------------------


def _initialize(scenario: Scenario):
    study = MakeStudyDiagram(scenario)
    simulator = Simulator(study.diagram)
    study.SetInitialState(simulator.get_mutable_context())
    simulator.Initialize()
    return study


def test_unsafe_initial_state_raises_through_initialize():
    # The sphere around the start point A: h_sphere(0) < 0.
    scenario = Scenario(
        spheres=[SphereSpec(center_m=[0.62, -0.70, 0.0], radius_m=0.05)]
    )
    with pytest.raises(
        UnsafeInitialStateError, match=r"violated: sphere0 \(h=-0.002\d* m\^2\)"
    ):
        _initialize(scenario)
    # The start below the table (z = 0 < 0.01): the table barrier is named.
    scenario = Scenario(planes=[PlaneSpec(offset_m=0.01)])
    with pytest.raises(UnsafeInitialStateError, match=r"plane0 \(h=-0.0099\d* m\)"):
        _initialize(scenario)


def _velocity_toward_table(speed_m_s: float) -> list[float]:
    """A joint velocity that moves the start's tool point down at speed_m_s."""
    terms = RobotTerms(MakeBaxterPlant(), [ControlPoint(frame="right_tool")])
    terms.Update(np.asarray(Scenario().q_start), np.zeros(7), dynamics=False)
    J_z = terms.points[0].J[2]
    return (-speed_m_s * J_z / (J_z @ J_z)).tolist()


def test_condition_13_is_checked_at_the_initial_state():
    """With hdot(0) = -0.2 m/s and h(0) = 0.05 m for the table, y2(0) > 0 needs
    c > 4 (condition 13 with m(0) = 1); the sphere needs less."""
    v0 = _velocity_toward_table(0.2)
    with pytest.raises(ConfigurationError, match=r"violates condition \(13\)") as e:
        _initialize(Scenario(initial_velocity_rad_s=v0, c=3.9))
    bound = float(str(e.value).split("max_i(-hdot_i(0)/h_i(0)) = ")[1].split()[0])
    assert bound == pytest.approx(0.2 / 0.05, rel=1e-3)  # the bound it reports
    _initialize(Scenario(initial_velocity_rad_s=v0, c=4.1))  # no error
    # ESf: the rate is 2 rho (hdot(0) + 2 rho h(0) > 0 suffices).
    with pytest.raises(ConfigurationError, match=r"condition \(13\)"):
        _initialize(Scenario(initial_velocity_rad_s=v0, filter="esf", rho=1.9))
    _initialize(Scenario(initial_velocity_rad_s=v0, filter="esf", rho=2.1))


@pytest.mark.parametrize(
    ("port", "value"),
    [("state", math.nan), ("state", math.inf), ("nominal_torque", -math.inf)],
)
def test_non_finite_input_port_is_refused(plant, port, value):
    dut = _table_filter(plant)
    context = dut.CreateDefaultContext()
    x = np.concatenate([Scenario().q_start, np.zeros(7)])
    tau = np.zeros(7)
    if port == "state":
        x[9] = value
    else:
        tau[3] = value
    dut.get_state_input_port().FixValue(context, x)
    dut.get_nominal_torque_input_port().FixValue(context, tau)
    simulator = Simulator(dut, context)
    with pytest.raises(NonFiniteSignalError, match=f"input port '{port}' holds"):
        simulator.Initialize()


# ---- scenario files -------------------------------------------------------

BAD_FILES = [
    ("c: [1.2\n", r"cannot be read as YAML: while parsing a flow sequence"),
    ("c: 1.2\nc: 2.0\n", r"duplicate key 'c'"),
    ("colour: red\n", r"unknown scenario field\(s\) colour; allowed: filter"),
    (
        "spheres:\n  - center_m: [0.7, -0.4, 0.2]\n    radius: 0.1\n",
        r"spheres\[0\] has unknown keys radius \(allowed: center_m, radius_m\)",
    ),
    ("c: fast\n", r"c='fast' must be of type float"),
    ("noise_seed: 1.5\n", r"noise_seed=1.5 must be of type int"),
    ("torque_saturation: 1\n", r"torque_saturation=1 must be of type bool"),
    ("spheres:\n  - center_m: [0.7, -0.4, 0.2]\n", r"spheres\[0\] is missing radius_m"),
    ("planes:\n  - {normal: [0, 0, 1]}\n", r"planes\[0\] is missing offset_m"),
    ("spheres:\n  - {center_m: [1, 2], radius_m: 0.1}\n", r"center_m=\[1.0, 2.0\]"),
    (
        "boxes:\n  - {center_m: [0.7, -0.4, 0.2], colour: red}\n",
        r"boxes\[0\] has unknown keys colour \(allowed: center_m, half_extents_m",
    ),
    ("filter: esf\nrho: -4\n", r"rho=-4.0 must be > 0"),
    ("radius: 0.1\n", r"unknown scenario field\(s\) radius; allowed: filter, dura"),
    ("duraton_s: 3\n", r"duraton_s \(did you mean duration_s\?\); allowed: .*rho"),
    ("", r"must hold a mapping of scenario fields; it holds NoneType"),
    ("- c: 1.2\n", r"it holds list"),
]


@pytest.mark.parametrize(("text", "message"), BAD_FILES)
def test_bad_scenario_file_is_refused_naming_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigurationError, match=message) as e:
        load_scenario(path)
    assert "bad.yaml" in str(e.value)


def test_missing_scenario_file(tmp_path):
    with pytest.raises(ConfigurationError, match="does not exist"):
        load_scenario(tmp_path / "nope.yaml")
    with pytest.raises(ConfigurationError, match="does not exist"):
        load_scenario(tmp_path)  # a directory


def test_a_partial_scenario_file_keeps_the_defaults(tmp_path):
    path = tmp_path / "ok.yaml"
    path.write_text(
        "c: 2.0\nspheres:\n  - {center_m: [0.7, -0.4, 0.2], radius_m: 0.1}\n"
    )
    scenario = load_scenario(path)
    assert scenario.c == 2.0 and scenario.spheres[0].radius_m == 0.1
    assert scenario.replace(c=1.2, spheres=[SphereSpec()]) == Scenario()


def test_a_box_entry_may_omit_fields_as_before(tmp_path):
    """Boxes, capsules and cylinders keep their defaults per field (0.2 files)."""
    path = tmp_path / "box.yaml"
    path.write_text("boxes:\n  - {center_m: [0.7, -0.4, 0.3]}\n")
    (box,) = load_scenario(path).boxes
    assert box == BoxSpec(center_m=[0.7, -0.4, 0.3])


# ---- the obstacle kinds ---------------------------------------------------

EVERY_KIND = Scenario(
    spheres=[SphereSpec(center_m=[0.7, -0.4, 0.2], radius_m=0.1)],
    planes=[PlaneSpec(normal=[0.0, 0.6, 0.8], offset_m=-0.05)],
    boxes=[BoxSpec(rpy_rad=[0.3, -0.2, 0.5])],
    capsules=[CapsuleSpec(start_m=[0.6, -0.5, 0.0], end_m=[0.8, -0.3, 0.3])],
    cylinders=[CylinderSpec(start_m=[0.6, -0.5, 0.0], end_m=[0.8, -0.3, 0.3])],
)


def _surface_points(shape, X_WG, rng) -> np.ndarray:
    """Points on the surface of a Drake shape at pose X_WG (planes: on it)."""
    name = type(shape).__name__
    u = rng.normal(size=(40, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    if name == "Sphere":
        local = shape.radius() * u
    elif name == "HalfSpace":
        local = np.column_stack([rng.uniform(-1, 1, (40, 2)), np.zeros(40)])
    elif name == "Box":
        half = 0.5 * np.array([shape.width(), shape.depth(), shape.height()])
        local = half * np.sign(u)  # the corners
    else:  # Capsule and Cylinder: z along the axis, the middle at the origin
        r, half = shape.radius(), 0.5 * shape.length()
        ring = r * u[:, :2] / np.linalg.norm(u[:, :2], axis=1, keepdims=True)
        z = rng.uniform(-half, half, 40)
        if name == "Cylinder":
            z = np.where(u[:, 2] > 0, half, -half)  # the rims
        local = np.column_stack([ring, z])
        if name == "Capsule":
            local = np.vstack([local, [0, 0, half + r], [0, 0, -half - r]])
    return (X_WG.GetAsMatrix4() @ np.column_stack([local, np.ones(len(local))]).T)[:3].T


def test_each_obstacle_kind_draws_the_shape_its_barrier_guards(rng):
    obstacles = scenario_obstacles(EVERY_KIND)
    assert [o.name for o in obstacles] == [
        "sphere0",
        "plane0",
        "box0",
        "capsule0",
        "cylinder0",
    ]
    assert [o.kind for o in obstacles] == list(OBSTACLE_KINDS)
    for obstacle in obstacles:
        barrier = obstacle.barrier()
        assert barrier.name == obstacle.name
        shape, X_WG = obstacle.geometry()
        for p in _surface_points(shape, X_WG, rng):
            assert barrier.distance(p) == pytest.approx(0.0, abs=1e-9), obstacle.name
        # The shape's centre (a half-space: below its plane) is inside.
        inside = X_WG.translation() - (0.01 * X_WG.rotation().col(2))
        assert barrier.distance(inside) < 0, obstacle.name


# ---- the command line -----------------------------------------------------


def _cli_error(capsys, argv) -> str:
    with pytest.raises(SystemExit) as e:
        main([*argv, "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("python -m ptsf_drake.run: error: ")
    return err


def _write(tmp_path, text: str):
    path = tmp_path / "scenario.yaml"
    path.write_text(text)
    return str(path)


CLI_BAD = [
    (["--filter", "cbf"], r"invalid choice: 'cbf'"),
    (["--filter", "esf", "--rho", "0"], r"rho=0.0 must be > 0"),
    (["--rho", "nan"], r"'nan' is not finite"),
    (["--c", "-1"], r"c=-1.0 must be"),
    (["--c", "abc"], r"'abc' is not a number"),
    (["--mu2-max", "0.5"], r"mu2_max=0.5 must be >= 1"),
    (["--duration", "0"], r"duration_s=0.0 must be > 0"),
    (["--sim-duration", "-1"], r"sim_duration_s=-1.0"),
    (["--velocity-noise", "-0.1"], r"velocity_noise_std_rad_s=-0.1"),
    (["--noise-seed", "-3"], r"noise_seed=-3"),
    (["--noise-seed", "1.5"], r"invalid int value: '1.5'"),
    (["--payload-kg", "-1"], r"payload_kg=-1.0"),
    (["--controller-damping-scale", "inf"], r"'inf' is not finite"),
    (["--no-such-option"], r"unrecognized arguments: --no-such-option"),
]


@pytest.mark.parametrize(("argv", "message"), CLI_BAD)
def test_cli_bad_option_exits_2_with_one_line(capsys, argv, message):
    import re

    assert re.search(message, _cli_error(capsys, argv))


@pytest.mark.parametrize(("text", "message"), [f[:2] for f in BAD_FILES[:8]])
def test_cli_bad_scenario_file_exits_2_with_one_line(capsys, tmp_path, text, message):
    import re

    err = _cli_error(capsys, ["--scenario", _write(tmp_path, text)])
    assert re.search(message, err)


def test_cli_missing_scenario_file(capsys, tmp_path):
    err = _cli_error(capsys, ["--scenario", str(tmp_path / "none.yaml")])
    assert "does not exist" in err


def test_cli_unsafe_start_and_unknown_frame(capsys, tmp_path):
    text = "spheres:\n  - {center_m: [0.62, -0.70, 0.0], radius_m: 0.05}\n"
    out = tmp_path / "out"
    err = _cli_error(
        capsys, ["--scenario", _write(tmp_path, text), "--output-dir", str(out)]
    )
    assert "the initial state is not safe" in err and "sphere0" in err
    assert not out.exists()  # nothing written for a refused run
    text = "control_points:\n  - {frame: gripper, p_BQ_m: [0, 0, 0]}\n"
    err = _cli_error(capsys, ["--scenario", _write(tmp_path, text)])
    assert "frame='gripper' is not a frame of the plant" in err


def test_cli_condition_13(capsys, tmp_path):
    v0 = ", ".join(f"{x:.9g}" for x in _velocity_toward_table(0.2))
    text = f"c: 3.9\ninitial_velocity_rad_s: [{v0}]\n"
    err = _cli_error(capsys, ["--scenario", _write(tmp_path, text)])
    assert "violates condition (13)" in err


def test_cli_subprocess_malformed_yaml_has_no_traceback(tmp_path):
    path = _write(tmp_path, "spheres: [ {center_m: [0.7, -0.4\n")
    result = subprocess.run(
        [sys.executable, "-m", "ptsf_drake.run", "--scenario", path, "--quiet"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "cannot be read as YAML" in result.stderr


def test_h_is_named_with_its_unit():
    from ptsf_drake.barriers import (
        JointLimitBarrier,
        MovingBarrier,
        PlaneBarrier,
        SphereBarrier,
    )
    from ptsf_drake.barriers.base import format_h

    ball = SphereBarrier(center_m=[0, 0, 0], radius_m=0.1)
    assert format_h(ball, -0.0025) == "-0.0025 m^2"
    assert format_h(PlaneBarrier(offset_m=0.0), -0.01) == "-0.01 m"
    assert format_h(PointBarrier(ball, ControlPoint("tool")), 0.5) == "0.5 m^2"
    assert format_h(MovingBarrier(shape=ball), 1.0) == "1 m^2"
    assert format_h(JointLimitBarrier("j", "lower", 0.0), 0.1).endswith(
        "rad (m: prismatic)"
    )

    class Squared(SphereBarrier):  # a new h: the sphere's unit is not its
        def value(self, p):
            return super().value(p) ** 2

    assert format_h(Squared(center_m=[0, 0, 0], radius_m=0.1), 2.0) == "2"
