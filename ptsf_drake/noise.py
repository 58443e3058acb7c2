"""Measurement noise as a system: seeded white noise on joint velocities."""

import math

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from ptsf_drake.errors import ConfigurationError


class VelocityNoise(LeafSystem):
    """Adds white Gaussian noise to the velocity half of a state vector.

    .. pydrake_system::

        name: VelocityNoise
        input_ports:
        - state
        output_ports:
        - measured_state

    ``measured_state = [q, v + w_k]`` with ``w_k ~ N(0, std^2 I)`` for the
    control tick ``k = floor(t / period_s)``: one sample per tick, held
    between ticks (the noise is applied at the control rate). ``w_k`` is drawn
    from a generator seeded with ``(seed, k)``, so a run is reproducible and
    does not depend on how often the port is evaluated.

    Args:
        num_positions: size of q (the first part of the state).
        num_velocities: size of v (the second part).
        std_rad_s: standard deviation of each velocity's noise (>= 0).
        period_s: the control period.
        seed: a non-negative integer.
    """

    def __init__(
        self,
        *,
        num_positions: int,
        num_velocities: int,
        std_rad_s: float,
        period_s: float,
        seed: int = 0,
    ):
        super().__init__()
        if not (math.isfinite(std_rad_s) and std_rad_s >= 0):
            raise ConfigurationError(f"std_rad_s={std_rad_s!r} must be finite, >= 0")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigurationError(f"period_s={period_s!r} must be finite, > 0")
        if not (isinstance(seed, int) and seed >= 0):
            raise ConfigurationError(f"seed={seed!r} must be an integer >= 0")
        self.std_rad_s = float(std_rad_s)
        self.period_s = float(period_s)
        self.seed = seed
        self._nq = num_positions
        self._nv = num_velocities
        size = num_positions + num_velocities
        self._state_port = self.DeclareVectorInputPort("state", size)
        self._measured_port = self.DeclareVectorOutputPort(
            "measured_state",
            size,
            self._CalcMeasuredState,
            {self.time_ticket(), self._state_port.ticket()},
        )

    def get_state_input_port(self):
        return self._state_port

    def get_measured_state_output_port(self):
        return self._measured_port

    def tick(self, t: float) -> int:
        """The control tick k whose sample is used at time t."""
        return math.floor(t / self.period_s + 1e-6)

    def Sample(self, k: int) -> np.ndarray:
        """The noise w_k added to the velocities at tick k."""
        rng = np.random.default_rng([self.seed, k])
        return self.std_rad_s * rng.standard_normal(self._nv)

    def _CalcMeasuredState(self, context, output: BasicVector):
        x = self._state_port.Eval(context).copy()
        x[self._nq :] += self.Sample(self.tick(context.get_time()))
        output.SetFromVector(x)
