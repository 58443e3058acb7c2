"""Shared fixtures: a small second plant, and the paper runs shared by tests."""

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

# A planar two-link arm in the x-z plane (not Baxter): links of 0.5 m and 0.4 m,
# 1 kg each, joints about y, gravity along -z, light damping.
PLANAR_ARM_URDF = """<?xml version="1.0"?>
<robot name="planar_arm">
  <link name="world"/>
  <link name="link1">
    <inertial><origin xyz="0 0 0.25"/><mass value="1.0"/>
      <inertia ixx="0.021" ixy="0" ixz="0" iyy="0.021" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0 0 0.2"/><mass value="1.0"/>
      <inertia ixx="0.0135" ixy="0" ixz="0" iyy="0.0135" iyz="0" izz="0.001"/>
    </inertial>
  </link>
  <link name="tip"/>
  <joint name="shoulder" type="revolute">
    <parent link="world"/><child link="link1"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="10"/>
    <dynamics damping="0.1"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.5"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="10"/>
    <dynamics damping="0.1"/>
  </joint>
  <joint name="tip_fixed" type="fixed">
    <parent link="link2"/><child link="tip"/><origin xyz="0 0 0.4"/>
  </joint>
  <transmission type="SimpleTransmission" name="t1">
    <actuator name="m1"/><joint name="shoulder"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
  <transmission type="SimpleTransmission" name="t2">
    <actuator name="m2"/><joint name="elbow"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>
</robot>
"""


def add_planar_arm(plant: MultibodyPlant):
    (instance,) = Parser(plant).AddModelsFromString(PLANAR_ARM_URDF, "urdf")
    return instance


def make_planar_arm(time_step: float = 0.0) -> MultibodyPlant:
    plant = MultibodyPlant(time_step=time_step)
    add_planar_arm(plant)
    plant.Finalize()
    return plant


@pytest.fixture(scope="session")
def planar_arm():
    return make_planar_arm()


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(20231)


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_terminal_summary(terminalreporter):
    """One line at the end of the run (after the short summary) when the
    browser tests were skipped for want of Chromium
    (tests/test_replay_browser.py), saying how to run them."""
    result = yield
    skipped = [
        report
        for report in terminalreporter.stats.get("skipped", [])
        if "test_replay_browser.py" in report.nodeid
        and "chromium" in str(report.longrepr).lower()
    ]
    if skipped:
        terminalreporter.write_line(
            f"{len(skipped)} browser test(s) skipped: no Chromium found. To run "
            "them: apt-get install chromium (or set PTSF_CHROMIUM to a Chromium "
            "binary); see README.md, 'Running the tests'.",
            yellow=True,
        )
    return result
