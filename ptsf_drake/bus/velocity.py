"""The velocity filter per message: :class:`VelocityEngine`.

:class:`~ptsf_drake.velocity_filter.VelocitySafetyFilter` is a LeafSystem (a
command held over each period in discrete state); the guard calls it once
per status: positions and the nominal velocity fixed on a context of its
own, the time set to the filter's, its periodic update evaluated
(``EvalUniquePeriodicDiscreteUpdate``) and kept, the safe velocity and the
diagnostics read back. ``Solve`` has :class:`~ptsf_drake.engine.
FilterEngine`'s shape for the guard (``tau_safe`` is the safe velocity).
"""

from types import SimpleNamespace

import numpy as np

from ptsf_drake.velocity_filter import VelocitySafetyFilter

#: The Panda's joint velocity limits (rad/s, franka_ros / the datasheet).
PANDA_VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
#: The Panda's joint acceleration limits (rad/s^2, the datasheet's; the FCI
#: stops the arm with a reflex on a velocity command that exceeds them).
PANDA_ACCELERATION_LIMITS = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])


class VelocityEngine:
    """The velocity filter (module docstring); the keywords are
    ``VelocitySafetyFilter``'s (``positions_input`` is set)."""

    mode = "velocity"

    def __init__(self, *, plant, barriers, schedule, period_s, **options):
        self.plant = plant
        self.filter = VelocitySafetyFilter(
            plant=plant,
            barriers=barriers,
            schedule=schedule,
            period_s=period_s,
            positions_input=True,
            **options,
        )
        self.barriers = self.filter.barriers
        self.context = self.filter.CreateDefaultContext()
        self._q = self.filter.get_state_input_port()
        self._v_nom = self.filter.get_nominal_velocity_input_port()
        self._slices = self.filter.diagnostics_slices()
        self._diag_port = self.filter.get_diagnostics_output_port()
        self._safe_port = self.filter.get_safe_velocity_output_port()

    @property
    def num_rows(self) -> int:
        return len(self.barriers)

    def BindRows(self):
        return self.filter._EvalRows(self.context)

    def Restart(self, v) -> None:
        """The acceleration bound's last command set to ``v`` (the measured
        velocity, within the limits): where the guard starts, or resumes
        after a silence in which the driver, not the filter, commanded."""
        lo, hi = self.filter.velocity_limits
        v = np.clip(np.asarray(v, dtype=float), lo, hi)
        self.context.get_mutable_discrete_state(self.filter._v_index).SetFromVector(v)

    def Solve(self, t, q, v, v_nom):
        """The safe velocity at (t, q) for ``v_nom`` (``v`` is not used)."""
        self.context.SetTime(float(t))
        self._q.FixValue(self.context, np.asarray(q, dtype=float))
        self._v_nom.FixValue(self.context, np.asarray(v_nom, dtype=float))
        update = self.filter.EvalUniquePeriodicDiscreteUpdate(self.context)
        self.context.SetDiscreteState(update)
        diag = self._diag_port.Eval(self.context)
        safe = self._safe_port.Eval(self.context).copy()
        return SimpleNamespace(
            tau_safe=safe,
            h=diag[self._slices["h"]].copy(),
            active=diag[self._slices["active"]] > 0.5,
            nu=None,
            status=int(diag[self._slices["qp_status"]][0]),
        )
