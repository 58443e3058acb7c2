"""The study in Meshcat: the scene (:mod:`~ptsf_drake.baxter.meshcat_scene`)
and the replays of finished runs (:mod:`~ptsf_drake.baxter.replay`), under one
name.

The live runs are in :mod:`~ptsf_drake.baxter.live` (``--meshcat``) and
:mod:`~ptsf_drake.baxter.interactive` (``--interactive``).
"""

from ptsf_drake.baxter.meshcat_scene import (
    FRAMES_PER_SECOND,
    SCENE_PREFIX,
    TABLE_MARGIN_M,
    TABLE_THICKNESS_M,
    AddStudyVisualization,
    FilterActivityVisualizer,
    MakeLocalMeshcat,
    StudyScene,
    StudyVisualization,
    frame_activity,
    reference_tool_path,
    set_default_view,
    shape_of_barrier,
    table_pose,
)
from ptsf_drake.baxter.replay import (
    COMPARISON_SPACING_M,
    RecordComparison,
    RecordReplay,
    ReplayLog,
    write_comparison_replay,
    write_replay,
)

__all__ = [
    "COMPARISON_SPACING_M",
    "FRAMES_PER_SECOND",
    "SCENE_PREFIX",
    "TABLE_MARGIN_M",
    "TABLE_THICKNESS_M",
    "AddStudyVisualization",
    "FilterActivityVisualizer",
    "MakeLocalMeshcat",
    "RecordComparison",
    "RecordReplay",
    "ReplayLog",
    "StudyScene",
    "StudyVisualization",
    "frame_activity",
    "reference_tool_path",
    "set_default_view",
    "shape_of_barrier",
    "table_pose",
    "write_comparison_replay",
    "write_replay",
]
