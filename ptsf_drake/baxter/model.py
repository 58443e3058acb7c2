"""Baxter's right arm: the model shipped in ``models/`` and its named frames.

The model is loaded through ``package://ptsf_drake/...`` URLs, so it is found
from any working directory, from a source checkout and from an installed wheel.
"""

import functools

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.framework import DiagramBuilder

from ptsf_drake.parsing import ConfigureParser

BAXTER_URL = "package://ptsf_drake/baxter_right_arm.urdf"

JOINT_NAMES = (
    "right_s0",
    "right_s1",
    "right_e0",
    "right_e1",
    "right_w0",
    "right_w1",
    "right_w2",
)
BASE_FRAME = "base"
HAND_FRAME = "right_hand"
TOOL_FRAME = "right_tool"
TOOL_OFFSET_M = 0.164975
"""Distance of the tool point beyond ``right_hand`` along its z axis (d7)."""

EFFORT_LIMITS_NM = np.array([50.0, 50.0, 50.0, 50.0, 15.0, 15.0, 15.0])
"""Torque limits the paper uses: 50 N m on joints 1-4, 15 N m on joints 5-7."""

# Table I: Baxter's Denavit-Hartenberg parameters (a, d, alpha, theta offset).
DH_TABLE = (
    (0.069, 0.27035, -np.pi / 2, 0.0),
    (0.0, 0.0, np.pi / 2, np.pi / 2),
    (0.069, 0.36435, -np.pi / 2, 0.0),
    (0.0, 0.0, np.pi / 2, 0.0),
    (0.010, 0.37429, -np.pi / 2, 0.0),
    (0.0, 0.0, np.pi / 2, 0.0),
    (0.0, 0.3945, 0.0, 0.0),
)
# Pose of the DH base (the S0 joint) in Baxter's base frame: position and yaw.
DH_BASE_POSITION_M = np.array([0.06403, -0.25903, 0.12963])
DH_BASE_YAW_RAD = -np.pi / 4


def AddBaxterRightArm(plant: MultibodyPlant) -> ModelInstanceIndex:
    """Adds Baxter's right arm (welded at its ``base`` frame) to ``plant``."""
    parser = Parser(plant)
    ConfigureParser(parser)
    (instance,) = parser.AddModels(url=BAXTER_URL)
    return instance


def MakeBaxterPlant(time_step: float = 0.0) -> MultibodyPlant:
    """Returns a finalized plant holding only the arm (no SceneGraph).

    A continuous plant (``time_step=0``) is what controllers and filters use to
    evaluate M, C v, G and kinematics; simulations use a discrete one.
    """
    plant = MultibodyPlant(time_step=time_step)
    AddBaxterRightArm(plant)
    plant.Finalize()
    return plant


@functools.cache
def baxter_plant() -> MultibodyPlant:
    """One :func:`MakeBaxterPlant` (continuous), built on first use and shared
    by the study's computations from logs (kinematics, gravity).

    Make contexts from it; never change it.
    """
    return MakeBaxterPlant()


def AddBaxterPlantSceneGraph(builder: DiagramBuilder, time_step: float):
    """Adds the arm with a SceneGraph to ``builder``; returns (plant, scene_graph).

    The plant is not finalized, so callers may add more before finalizing.
    """
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=time_step)
    AddBaxterRightArm(plant)
    return plant, scene_graph


def dh_tool_position(q: np.ndarray) -> np.ndarray:
    """Tool point in Baxter's ``base`` frame from Table I's DH chain.

    Independent of the URDF; used to check the model. Standard DH convention:
    ``T_i = Rz(q_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
    """
    c, s = np.cos(DH_BASE_YAW_RAD), np.sin(DH_BASE_YAW_RAD)
    X = np.eye(4)
    X[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    X[:3, 3] = DH_BASE_POSITION_M
    for (a, d, alpha, offset), qi in zip(DH_TABLE, q, strict=True):
        ct, st = np.cos(qi + offset), np.sin(qi + offset)
        ca, sa = np.cos(alpha), np.sin(alpha)
        X = X @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0.0, sa, ca, d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return X[:3, 3]
