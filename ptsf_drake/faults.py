"""Disturbances and fault injection for robustness studies and tests.

- :class:`VelocityNoise`: a measurement block that adds seeded white Gaussian
  noise to the joint velocities the controller and the filter see (the
  paper's experiment had noisy velocities, Section VI).
- :class:`FailingSolver`: wraps a QP solver and makes chosen solves fail
  (a failure status or a non-finite solution), to exercise the filter's
  fallback (eq. 29).
- :class:`CorruptedBarrier`: a barrier whose value and derivatives turn
  non-finite after a number of evaluations (non-finite QP data).

See ``docs/reliability.md`` for what each fault does to a run.
"""

import math
from collections.abc import Callable

import numpy as np
from pydrake.solvers import (
    DaqpSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    SolverInterface,
)
from pydrake.systems.framework import BasicVector, LeafSystem

from ptsf_drake.barriers import Barrier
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


class FailingSolver:
    """A QP solver whose chosen solves fail: fault injection for the filter.

    It solves with ``solver`` (default DAQP) and then, on the solves for which
    ``fail(call_index)`` is true, overwrites the result: either its status
    with ``result_code`` (for example ``kInfeasibleConstraints`` or
    ``kSolverSpecificError``) or, with ``nan_solution=True``, its solution
    with NaNs while the status still says solved. It offers the part of
    ``SolverInterface`` that ``SafetyFilter`` uses.

    Args:
        fail: which solves fail, by their index from 0 (default: every one).
        result_code: the reported status of a failed solve.
        nan_solution: report success with a non-finite solution instead.
        solver: the solver doing the work.
    """

    def __init__(
        self,
        *,
        fail: Callable[[int], bool] | None = None,
        result_code: SolutionResult = SolutionResult.kInfeasibleConstraints,
        nan_solution: bool = False,
        solver: SolverInterface | None = None,
    ):
        self._fail = fail if fail is not None else (lambda k: True)
        self._code = result_code
        self._nan = bool(nan_solution)
        self._solver = solver if solver is not None else DaqpSolver()
        self.calls = 0
        self.failures = 0

    def available(self) -> bool:
        return self._solver.available()

    def enabled(self) -> bool:
        return self._solver.enabled()

    def solver_id(self):
        return self._solver.solver_id()

    def Solve(
        self,
        prog: MathematicalProgram,
        initial_guess,
        solver_options,
        result: MathematicalProgramResult,
    ) -> None:
        self._solver.Solve(prog, initial_guess, solver_options, result)
        k, self.calls = self.calls, self.calls + 1
        if not self._fail(k):
            return
        self.failures += 1
        if self._nan:
            result.set_x_val(np.full(prog.num_vars(), np.nan))
        else:
            result.set_solution_result(self._code)


class CorruptedBarrier(Barrier):
    """Wraps a barrier; from evaluation ``after_calls`` on, returns NaNs.

    Counts calls of :meth:`value`. Models a broken user barrier or corrupted
    obstacle data (non-finite QP data).
    """

    def __init__(self, inner: Barrier, *, after_calls: int):
        self._inner = inner
        self.name = inner.name
        self.after_calls = int(after_calls)
        self.calls = 0

    @property
    def corrupted(self) -> bool:
        return self.calls > self.after_calls

    def value(self, p):
        self.calls += 1
        return math.nan if self.corrupted else self._inner.value(p)

    def gradient(self, p):
        g = self._inner.gradient(p)
        return np.full_like(g, np.nan) if self.corrupted else g

    def hessian(self, p):
        return self._inner.hessian(p)

    def distance(self, p):
        return self._inner.distance(p)
