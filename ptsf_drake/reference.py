"""The 6-s "parabolic" reference of the paper's pick-and-place task.

Meaning of "parabolic" here: every joint follows a parabola in a phase
variable s, through three configurations: the start A (s = 0), the apex B
(s = 1/2) and the goal C on the table (s = 1)::

    q_d(s) = q_A + (-3 q_A + 4 q_B - q_C) s + (2 q_A - 4 q_B + 2 q_C) s^2.

The phase follows the degree-7 rest-to-rest law
``s(t) = 35 x^4 - 84 x^5 + 70 x^6 - 20 x^7`` with ``x = t / T``, so velocity,
acceleration and jerk are zero at t = 0 and t = T and the reference is C3 on
[0, T] (C-infinity inside), constant after T. The tool point then rises from A,
turns near B at t = T/2 and comes down onto the table at C. The paper's
trajectory (its ref. [13]) is not published; this one has the same shape.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from ptsf_drake.errors import ConfigurationError


def phase(t: float, T: float) -> tuple[float, float, float, float]:
    """s(t) and its first three time derivatives (septic rest-to-rest law)."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    if t >= T:
        return 1.0, 0.0, 0.0, 0.0
    x = t / T
    x2, x3 = x * x, x * x * x
    s = x3 * x * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3)
    ds = x3 * (140.0 - 420.0 * x + 420.0 * x2 - 140.0 * x3) / T
    dds = x2 * (420.0 - 1680.0 * x + 2100.0 * x2 - 840.0 * x3) / T**2
    ddds = x * (840.0 - 5040.0 * x + 8400.0 * x2 - 4200.0 * x3) / T**3
    return s, ds, dds, ddds


class ParabolicReference(LeafSystem):
    """Desired joint positions, velocities, accelerations (and jerk) in time.

    .. pydrake_system::

        name: ParabolicReference
        output_ports:
        - q_desired
        - v_desired
        - vdot_desired
        - desired

    ``desired`` is ``(q_desired, v_desired, vdot_desired)`` in one vector
    (3n), for a ``PrescribedTimeController``'s ``desired`` input: one port
    evaluation a tick instead of three (docs/performance.md).

    Args:
        q_start: configuration at t = 0 (point A).
        q_apex: configuration at t = T/2 (point B).
        q_goal: configuration at t = T (point C).
        duration_s: T, the task duration.
    """

    def __init__(self, *, q_start, q_apex, q_goal, duration_s: float = 6.0):
        super().__init__()
        qa, qb, qc = (np.asarray(q, dtype=float) for q in (q_start, q_apex, q_goal))
        if not (qa.ndim == 1 and qa.shape == qb.shape == qc.shape):
            raise ConfigurationError(
                "q_start, q_apex and q_goal must be vectors of one length; got "
                f"shapes {qa.shape}, {qb.shape}, {qc.shape}"
            )
        if not all(np.all(np.isfinite(q)) for q in (qa, qb, qc)):
            raise ConfigurationError("q_start, q_apex and q_goal must be finite")
        if not (np.isfinite(duration_s) and duration_s > 0):
            raise ConfigurationError(f"duration_s={duration_s!r} must be > 0")
        self.duration_s = float(duration_s)
        self._c0 = qa
        self._c1 = -3.0 * qa + 4.0 * qb - qc
        self._c2 = 2.0 * qa - 4.0 * qb + 2.0 * qc
        self._coefficients = np.vstack([self._c0, self._c1, self._c2])
        n = qa.size
        # (q, v, vdot, jerk) at the context's time, computed once per time
        # for the three output ports (docs/performance.md).
        self._at_time = self.DeclareCacheEntry(
            "reference_at_time",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(np.zeros((4, n))),
                calc=lambda context, value: value.set_value(
                    self._Stacked(context.get_time())
                ),
            ),
            {self.time_ticket()},
        )
        self._q_port = self.DeclareVectorOutputPort(
            "q_desired", n, self._CalcQ, {self.time_ticket()}
        )
        self._v_port = self.DeclareVectorOutputPort(
            "v_desired", n, self._CalcV, {self.time_ticket()}
        )
        self._vdot_port = self.DeclareVectorOutputPort(
            "vdot_desired", n, self._CalcVdot, {self.time_ticket()}
        )
        self._desired_port = self.DeclareVectorOutputPort(
            "desired", 3 * n, self._CalcDesired, {self.time_ticket()}
        )

    def Evaluate(self, t: float) -> tuple[np.ndarray, ...]:
        """Returns (q, v, vdot, jerk) of the reference at time t."""
        q, v, vdot, jerk = self._Stacked(t)
        return q, v, vdot, jerk

    def _Stacked(self, t: float) -> np.ndarray:
        # q = c0 + s c1 + s^2 c2 and its time derivatives by the chain rule,
        # as one product with the coefficient rows (c0, c1, c2).
        s, ds, dds, ddds = phase(t, self.duration_s)
        weights = np.array(
            [
                [1.0, s, s * s],
                [0.0, ds, 2.0 * s * ds],
                [0.0, dds, 2.0 * (ds * ds + s * dds)],
                [0.0, ddds, 6.0 * ds * dds + 2.0 * s * ddds],
            ]
        )
        return weights @ self._coefficients

    def _CalcQ(self, context, output: BasicVector):
        output.SetFromVector(self._at_time.Eval(context)[0])

    def _CalcV(self, context, output: BasicVector):
        output.SetFromVector(self._at_time.Eval(context)[1])

    def _CalcVdot(self, context, output: BasicVector):
        output.SetFromVector(self._at_time.Eval(context)[2])

    def _CalcDesired(self, context, output: BasicVector):
        # Rows 0-2 of the stacked product: the same numbers as the three ports.
        output.SetFromVector(self._Stacked(context.get_time())[:3].reshape(-1))

    def get_desired_output_port(self):
        """``(q_desired, v_desired, vdot_desired)`` stacked (3n)."""
        return self._desired_port

    def get_q_desired_output_port(self):
        return self._q_port

    def get_v_desired_output_port(self):
        return self._v_port

    def get_vdot_desired_output_port(self):
        return self._vdot_port
