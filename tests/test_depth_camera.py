"""The depth-camera example: a closed loop from rendered depth images (VTK)
through the point-cloud rows keeps the arm clear of the true geometry."""

import numpy as np
import pytest

from ptsf_drake.errors import ConfigurationError
from ptsf_drake.examples import depth_camera


@pytest.mark.slow
def test_the_camera_alone_keeps_the_arm_clear_of_what_it_sees():
    """The Panda's nominal runs into the carton (in contact, < 0); filtered
    from the camera's cloud alone, the measured arm's closest true SceneGraph
    distance stays >= 0 at every plant step and the hand reaches the goal."""
    duration = 3.5
    free = depth_camera.simulate("panda", "none", duration_s=duration)
    assert free.distance_m.min() < 0.0
    run = depth_camera.simulate("panda", "camera", duration_s=duration)
    assert len(run.distance_m) >= duration / depth_camera.PERIOD_S
    assert run.distance_m.min() >= 0.0
    assert run.summary["time_to_goal_s"] is not None
    assert run.summary["clouds"] >= int(duration * 30) - 1
    assert run.summary["cloud_points"] > 1000
    assert np.isfinite(run.summary["filter_tick_us"])


def test_the_example_refuses_an_unknown_obstacle_mode():
    with pytest.raises(
        ConfigurationError, match="obstacles='table' must be one of camera"
    ):
        depth_camera.MakeDepthCameraDiagram("panda", "table")
