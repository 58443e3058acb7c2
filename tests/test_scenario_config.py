"""The Baxter scenario's filter section as a SafetyFilterConfig."""

import textwrap

import pytest

from ptsf_drake.baxter.diagram import AddStudySafetyFilter, MakeControllerPlant
from ptsf_drake.baxter.scenario import (
    BoxSpec,
    CapsuleSpec,
    ControlPointSpec,
    CylinderSpec,
    Scenario,
    SphereSpec,
    filter_config,
    load_scenario,
    with_filter_config,
)
from ptsf_drake.config import Esf, Ptsf
from ptsf_drake.errors import ConfigurationError

SCENARIOS = {
    "paper": Scenario(),
    "esf": Scenario(filter="esf", rho=1.5),
    "blend": Scenario(c=2.0, mu2_max=4.0, mu2_blend=1.0, control_period_s=2e-3),
    "robust": Scenario(robust=True, robust_margin_rad_s2=0.03),
    "limits": Scenario(torque_limits=True),
    "many": Scenario(
        spheres=[SphereSpec(), SphereSpec(center_m=[0.5, -0.5, 0.4], radius_m=0.1)],
        boxes=[BoxSpec(rpy_rad=[0.1, 0.2, 0.3])],
        capsules=[CapsuleSpec()],
        cylinders=[CylinderSpec(clearance_m=0.01)],
        control_points=[
            ControlPointSpec(),
            ControlPointSpec(frame="right_hand", p_BQ_m=[0.0, 0.0, 0.05]),
        ],
        joint_limits=True,
        joint_limit_margin_rad=0.07,
    ),
}


@pytest.mark.parametrize("name", SCENARIOS)
def test_the_filter_section_round_trips(name):
    scenario = SCENARIOS[name]
    assert with_filter_config(Scenario(), filter_config(scenario)) == scenario


def test_the_paper_filter_config():
    config = filter_config(Scenario())
    assert config.schedule == Ptsf(T=6.0, c=1.2, mu2_max=6.25, blend=2.5)
    assert [o.name for o in config.obstacles] == ["sphere0", "plane0"]
    assert config.obstacles[0].radius_m == 0.15
    assert [cp.frame for cp in config.control_points] == ["right_tool"]
    assert config.joint_limits is config.torque_limits is None
    assert config.disturbance_observer is None and config.margin_rad_s2 == 0.0
    assert filter_config(Scenario(filter="esf", rho=1.5)).schedule == Esf(rho=1.5)


def test_the_study_filter_is_built_from_the_config():
    from pydrake.systems.framework import DiagramBuilder

    scenario = SCENARIOS["robust"]
    plant = MakeControllerPlant()
    dut = AddStudySafetyFilter(DiagramBuilder(), scenario, plant)
    assert dut.margin_rad_s2 == 0.03
    assert dut.torque_limits[1].tolist() == [50.0] * 4 + [15.0] * 3
    assert dut.period_s == scenario.control_period_s


FLAT = """\
filter: esf
rho: 1.5
spheres: [{center_m: [0.7, -0.42, 0.23], radius_m: 0.12}]
planes: [{normal: [0, 0, 1], offset_m: -0.05}]
boxes: [{center_m: [0.6, -0.6, 0.1], half_extents_m: [0.05, 0.05, 0.05]}]
control_points:
  - {frame: right_tool, p_BQ_m: [0, 0, 0]}
  - {frame: right_hand, p_BQ_m: [0, 0, 0.05]}
joint_limits: true
joint_limit_margin_rad: 0.07
robust: true
observer_gains_per_s: [30, 30, 30, 30, 30, 30, 30]
robust_margin_rad_s2: 0.01
nominal_k: 1.5
"""

SECTION = """\
nominal_k: 1.5
safety_filter:
  schedule: !Esf {rho: 1.5}
  control_points:
    - {frame: right_tool}
    - {frame: right_hand, p_BQ_m: [0, 0, 0.05]}
  obstacles:
    - !SphereObstacle {center_m: [0.7, -0.42, 0.23], radius_m: 0.12}
    - !BoxObstacle {center_m: [0.6, -0.6, 0.1], half_extents_m: [0.05, 0.05, 0.05]}
    - !PlaneObstacle {normal: [0, 0, 1], offset_m: -0.05}
  joint_limits: {margin_rad: 0.07}
  disturbance_observer: {gain_per_s: [30]}
  margin_rad_s2: 0.01
  torque_limits: {}
"""


def _load(tmp_path, text, name="scenario.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return load_scenario(path)


def test_a_section_file_is_the_flat_file(tmp_path):
    flat = _load(tmp_path, FLAT, "flat.yaml")
    assert _load(tmp_path, SECTION) == flat
    assert flat.boxes[0].center_m == [0.6, -0.6, 0.1] and flat.nominal_k == 1.5
    assert _load(tmp_path, "safety_filter: null\n") == Scenario(filter="none")


BAD_SECTIONS = [
    ("rho: 2\nsafety_filter: {schedule: !Esf {rho: 1.5}}", r"safety_filter sets rho"),
    ("safety_filter: {schedule: !Ptsf {T: 3.0}}", r"schedule\.T=3\.0 must equal"),
    (
        "safety_filter: {obstacles: [!SphereObstacle {center_m: [1, 0, 0], "
        "radius_m: 0.1, name: ball}]}",
        r"obstacles\[0\]\.name='ball'.*'sphere0'",
    ),
    (
        "safety_filter: {obstacles: [!SphereObstacle {center_m: [1, 0, 0], "
        "radius: 0.1}]}",
        r"safety_filter\.obstacles\[0\]\.radius is not a field of SphereObstacle",
    ),
    (
        "safety_filter: {control_points: [{frame: right_tool, radius_m: 0.05}]}",
        r"control_points\[0\]\.radius_m=0\.05",
    ),
    ("safety_filter: {margin_rad_s2: 0.02}", r"margin_rad_s2=0\.02.*observer"),
    ("safety_filter: {solver: osqp}", r"solver='osqp'"),
    ("safety_filter: {scene_barriers: {robot_instances: [baxter]}}", r"scene"),
    ("safety_filter: {period_s: fast}", r"safety_filter\.period_s='fast'"),
    (
        "safety_filter: {obstacles: [!SphereObstacle {center_m: [1, 0, 0], "
        "radius_m: -0.1}]}",
        r"spheres\[0\]\.radius_m=-0\.1 must be > 0",
    ),
]


@pytest.mark.parametrize(("text", "message"), BAD_SECTIONS)
def test_bad_sections_name_the_field(tmp_path, text, message):
    with pytest.raises(ConfigurationError, match=message):
        _load(tmp_path, text)
