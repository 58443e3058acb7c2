"""The Baxter model in models/: kinematics against Table I, dynamics, packaging."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from ptsf_drake.baxter.model import (
    EFFORT_LIMITS_NM,
    JOINT_NAMES,
    TOOL_FRAME,
    MakeBaxterPlant,
    dh_tool_position,
)
from ptsf_drake.robot_terms import RobotTerms

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _joint_limits(plant):
    lo = plant.GetPositionLowerLimits()
    hi = plant.GetPositionUpperLimits()
    return lo, hi


def test_joints_limits_damping_efforts(plant):
    assert plant.num_positions() == 7
    for i, name in enumerate(JOINT_NAMES):
        joint = plant.GetJointByName(name)
        assert joint.position_start() == i
        assert joint.default_damping_vector()[0] == pytest.approx(0.7)
    lo, hi = _joint_limits(plant)
    np.testing.assert_allclose(lo[[1, 3, 5]], [-2.147, -0.05, -1.5708], atol=1e-4)
    np.testing.assert_allclose(hi[[1, 3, 5]], [1.047, 2.618, 2.094], atol=1e-4)
    efforts = [
        plant.get_joint_actuator(i).effort_limit()
        for i in plant.GetJointActuatorIndices()
    ]
    np.testing.assert_array_equal(efforts, EFFORT_LIMITS_NM)


def test_tool_forward_kinematics_matches_table_I(plant, rng):
    """The URDF chain and the DH chain of Table I agree within 0.1 mm."""
    context = plant.CreateDefaultContext()
    tool = plant.GetFrameByName(TOOL_FRAME)
    lo, hi = _joint_limits(plant)
    worst = 0.0
    for _ in range(300):
        q = rng.uniform(lo, hi)
        plant.SetPositions(context, q)
        p = tool.CalcPoseInWorld(context).translation()
        worst = max(worst, np.linalg.norm(p - dh_tool_position(q)))
    assert worst < 1e-4
    # And the two differ by more than rounding: the check is not vacuous.
    assert worst > 1e-6


def test_tool_frame_is_offset_from_hand(plant, rng):
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, rng.uniform(-1, 1, 7))
    X_WH = plant.GetFrameByName("right_hand").CalcPoseInWorld(context)
    X_WT = plant.GetFrameByName(TOOL_FRAME).CalcPoseInWorld(context)
    np.testing.assert_allclose(
        X_WH.inverse().multiply(X_WT).translation(), [0, 0, 0.164975], atol=1e-12
    )


def test_mass_matrix_symmetric_positive_definite(plant, rng):
    terms = RobotTerms(plant)
    lo, hi = _joint_limits(plant)
    for _ in range(50):
        terms.Update(rng.uniform(lo, hi), rng.normal(size=7), kinematics=False)
        M = terms.M
        np.testing.assert_allclose(M, M.T, atol=1e-12)
        eig = np.linalg.eigvalsh(M)
        assert eig[0] > 1e-5
    # The arm's total mass is the published one (sum of the seven links + hand).
    masses = [
        plant.GetBodyByName(name).default_mass()
        for name in [
            "right_upper_shoulder",
            "right_lower_shoulder",
            "right_upper_elbow",
            "right_lower_elbow",
            "right_upper_forearm",
            "right_lower_forearm",
            "right_wrist",
            "right_hand",
        ]
    ]
    assert sum(masses) == pytest.approx(19.71082, abs=1e-5)


def test_gravity_torque_on_shoulder_is_tens_of_newton_metres(plant):
    terms = RobotTerms(plant)
    q_start = [-0.3975, -0.5221, 0.8921, 1.2749, -0.8152, 1.1863, -0.5399]
    terms.Update(np.array(q_start), np.zeros(7), kinematics=False)
    # bias = G at rest; the errata quote 30-40 N m at s1 for this task.
    assert 25.0 < abs(terms.bias[1]) < 45.0


def test_loads_from_another_working_directory(tmp_path):
    code = (
        "from ptsf_drake.baxter.model import MakeBaxterPlant;"
        "p = MakeBaxterPlant(); print(p.num_positions())"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "7"


def test_wheel_ships_the_models_and_loads_them(tmp_path):
    """Build the wheel, unpack it alone on sys.path, load the arm from it."""
    # `uv run` names its own executable in UV.
    uv = os.environ.get("UV") or shutil.which("uv")
    if uv is None:
        pytest.skip("uv is not available to build the wheel")
    dist = tmp_path / "dist"
    build = subprocess.run(
        [uv, "build", "--wheel", "--out-dir", str(dist), str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert build.returncode == 0, build.stderr
    (wheel,) = dist.glob("ptsf_drake-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "ptsf_drake/models/package.xml" in names
    assert "ptsf_drake/models/baxter_right_arm.urdf" in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    code = (
        "import ptsf_drake, ptsf_drake.baxter as b, ptsf_drake.parsing as m;"
        "p = b.MakeBaxterPlant();"
        "print(ptsf_drake.__file__); print(m.models_dir()); print(p.num_positions())"
    )
    run = subprocess.run(
        [
            sys.executable,
            "-I",
            "-c",
            f"import sys; sys.path.insert(0, {str(site)!r}); "
            f"sys.path.append({_drake_site()!r}); " + code,
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    module_file, models, nq = run.stdout.split()
    assert module_file.startswith(str(site))
    assert models.startswith(str(site))
    assert nq == "7"


def _drake_site() -> str:
    import pydrake

    return str(Path(pydrake.__file__).resolve().parent.parent)
