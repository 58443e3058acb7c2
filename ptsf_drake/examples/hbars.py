"""The velocity filter's h bars in Meshcat: one bar per obstacle, its length
h / h(0) of the obstacle's smallest row, green, orange while a row binds.

The study's bars (``ptsf_drake.baxter.meshcat_scene.StudyScene``) belong to
its scenario's obstacles; these take any filter's rows, grouped by the
obstacle of their ``scene_barriers`` label (``"<obstacle>@<robot sphere>"``).
"""

from collections.abc import Sequence

import numpy as np
from pydrake.geometry import Box, Meshcat, Rgba
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

BAR_LENGTH_M = 0.3
BAR_HEIGHT_M = 0.02
BAR_SPACING_M = 0.04
BAR_MIN_SCALE = 1e-3
IDLE_RGBA = Rgba(0.2, 0.8, 0.3, 1.0)
ACTIVE_RGBA = Rgba(1.0, 0.55, 0.1, 1.0)
PUBLISH_PERIOD_S = 0.04


def obstacle_of(label: str) -> str:
    """``ball@sphere0#2`` -> ``ball``."""
    return label.split("@", 1)[0]


class HBarsVisualizer(LeafSystem):
    """Reads a ``VelocitySafetyFilter``'s diagnostics and sets the bars under
    ``/h_bars`` (a bar's length is its node's ``scale``).

    Args:
        meshcat: where to draw.
        labels: the filter's barrier labels, in its rows' order.
        filter: the ``VelocitySafetyFilter`` (for its diagnostics slices).
        X_WB: where the bars' column sits in the world.
    """

    def __init__(
        self,
        meshcat: Meshcat,
        labels: Sequence[str],
        filter,
        X_WB: RigidTransform | None = None,
    ):
        super().__init__()
        self._meshcat = meshcat
        self._slices = filter.diagnostics_slices()
        self.obstacles = list(dict.fromkeys(obstacle_of(x) for x in labels))
        self._rows = [
            np.array([obstacle_of(x) == name for x in labels])
            for name in self.obstacles
        ]
        self._h0 = None
        self.DeclareVectorInputPort(
            "diagnostics", filter.get_diagnostics_output_port().size()
        )
        self.DeclarePeriodicPublishEvent(PUBLISH_PERIOD_S, 0.0, self._Publish)
        self.DeclareInitializationPublishEvent(self._Publish)
        meshcat.Delete("/h_bars")
        meshcat.SetTransform("/h_bars", X_WB or RigidTransform([0.0, 0.6, 0.8]))
        for k, name in enumerate(self.obstacles):
            level = f"/h_bars/{name}"
            meshcat.SetTransform(level, RigidTransform([0.0, 0.0, -k * BAR_SPACING_M]))
            for state, rgba in (("idle", IDLE_RGBA), ("active", ACTIVE_RGBA)):
                bar = f"{level}/scaled/{state}"
                meshcat.SetObject(bar, Box(BAR_LENGTH_M, 0.004, BAR_HEIGHT_M), rgba)
                meshcat.SetTransform(bar, RigidTransform([0.5 * BAR_LENGTH_M, 0, 0]))
            meshcat.SetProperty(f"{level}/scaled/active", "visible", False)

    def Scales(self, h: np.ndarray) -> np.ndarray:
        """Per obstacle: min h of its rows over its min h at the first call,
        clipped to [BAR_MIN_SCALE, 1]."""
        per = np.array([h[rows].min() for rows in self._rows])
        if self._h0 is None:
            self._h0 = np.where(per > 0, per, 1.0)
        return np.clip(per / self._h0, BAR_MIN_SCALE, 1.0)

    def _Publish(self, context):
        diag = self.get_input_port().Eval(context)
        scales = self.Scales(diag[self._slices["h"]])
        active = diag[self._slices["active"]] > 0.5
        for k, name in enumerate(self.obstacles):
            level = f"/h_bars/{name}/scaled"
            self._meshcat.SetProperty(level, "scale", [float(scales[k]), 1.0, 1.0])
            on = bool(active[self._rows[k]].any())
            self._meshcat.SetProperty(f"{level}/idle", "visible", not on)
            self._meshcat.SetProperty(f"{level}/active", "visible", on)
