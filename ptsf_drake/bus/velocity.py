"""The velocity filter per message: :class:`VelocityEngine`.

The guard calls the engine of :class:`~ptsf_drake.velocity_filter.
VelocitySafetyFilter` (:class:`~ptsf_drake.engine.FilterEngine` with a
:class:`~ptsf_drake.engine.VelocityLevel`) once per status, with no diagram:
the rows as built, its own workspace, and the state a filter's context would
hold (the last command, which the acceleration bound reads, and the count of
failed QPs) kept here. ``Solve`` has the torque engine's shape for the guard
(the result's ``output``, also named ``tau_safe``, is the safe velocity).
"""

import numpy as np

from ptsf_drake.engine import EngineResult
from ptsf_drake.velocity_filter import MakeVelocityEngine

#: The Panda's joint velocity limits (rad/s, franka_ros / the datasheet).
PANDA_VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
#: The Panda's joint acceleration limits (rad/s^2, the datasheet's; the FCI
#: stops the arm with a reflex on a velocity command that exceeds them).
PANDA_ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])


class VelocityEngine:
    """The velocity filter (module docstring); the keywords are
    ``VelocitySafetyFilter``'s (``curvature_bound`` None to compute it for
    every row, the default; ``obstacle_region_m``, ``kinks``; no
    ``positions_input``)."""

    mode = "velocity"

    def __init__(
        self,
        *,
        plant,
        barriers,
        schedule,
        period_s,
        curvature_bound=None,
        obstacle_region_m=None,
        kinks="raise",
        **options,
    ):
        self.plant = plant
        barriers = list(barriers)
        self.engine = MakeVelocityEngine(
            plant=plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            curvature_bound=curvature_bound,
            obstacle_region_m=obstacle_region_m,
            kinks=kinks,
            **options,
        )
        self.barriers = self.engine.barriers
        self._workspace = self.engine.CreateWorkspace()
        self._rows = self.engine.BindRows()
        self._slices = self.engine.diagnostics_slices()
        self._previous = np.zeros(self.engine.level.n)  # the last command
        self._failures = 0.0

    @property
    def num_rows(self) -> int:
        return self.engine.num_rows

    def BindRows(self):
        return self.engine.BindRows()

    def CalcRows(self, t, q, v, rows):
        """(A, lb, h, e) at (t, q) (``v`` is not used)."""
        return self.engine.CalcRows(t, q, None, rows)

    def Restart(self, v) -> None:
        """The acceleration bound's last command set to ``v`` (the measured
        velocity, within the limits): where the guard starts, or resumes
        after a silence in which the driver, not the filter, commanded."""
        lo, hi = self.engine.level.velocity_limits
        self._previous = np.clip(np.asarray(v, dtype=float), lo, hi)

    def Solve(self, t, q, v, v_nom) -> EngineResult:
        """The safe velocity at (t, q) for ``v_nom`` (``v`` is not used)."""
        result = self.engine.Tick(
            self._workspace,
            self._rows,
            float(t),
            np.asarray(q, dtype=float),
            np.asarray(v_nom, dtype=float),
            failures=self._failures,
            previous=self._previous,
        )
        self._previous = result.output.copy()
        diag = result.diagnostics.copy()
        self._failures = float(diag[self._slices["qp_failures"]][0])
        return EngineResult(
            output=self._previous.copy(),
            nu=None,
            nu_nom=None,
            status=int(result.status),
            diagnostics={k: diag[s] for k, s in self._slices.items()},
        )
