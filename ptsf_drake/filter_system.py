"""The shape both filter LeafSystems share: an engine behind ports and state.

:class:`FilterSystem` holds a :class:`~ptsf_drake.engine.FilterEngine`; a
context holds the engine's scratch (a cache entry: the model's context, the
QP's programs and working set, the timings), the obstacles' parameters and
motion inputs (``obstacle_inputs.py``), and the discrete state: the output
(the safe torque, or velocity: also the last command that the velocity
level's acceleration bound reads) and the diagnostics (with the count of
failed QPs). A periodic update runs one :meth:`FilterEngine.Tick
<ptsf_drake.engine.FilterEngine.Tick>` and copies its result into the state,
which the two output ports publish (a zero-order hold).
"""

import copy
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import (
    Context,
    DiscreteValues,
    EventStatus,
    LeafSystem,
    OutputPort,
    ValueProducer,
)

from ptsf_drake.barriers.base import format_h
from ptsf_drake.engine import FilterEngine
from ptsf_drake.errors import (
    ConfigurationError,
    NonFiniteSignalError,
    UnsafeInitialStateError,
)
from ptsf_drake.obstacle_inputs import ObstacleInputs
from ptsf_drake.schedules import GainSchedule


class FilterSystem(ObstacleInputs, LeafSystem):
    """A filter LeafSystem over an engine (module docstring); a subclass
    declares its input ports, then calls :meth:`_DeclareFilter`, and
    supplies ``_Update``."""

    def _DeclareFilter(self, engine: FilterEngine, period_s: float, output: str):
        self._engine = engine
        self.period_s = float(period_s)
        self._barriers = engine.barriers
        self._m = engine.num_rows
        n = engine.level.n
        self._n = n
        model = engine.model_workspace
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(copy.deepcopy(model)),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        # Per row with a geometry vector, a numeric parameter; per moving
        # obstacle, an input port; the rows bound to a context's parameters
        # are a cache entry of that context.
        self._DeclareObstacleInputs(
            self._barriers, engine.built_rows, engine.input_sizes, engine.BindRows
        )
        self._slices = engine.diagnostics_slices()
        self._failures_index = self._slices["qp_failures"].start
        self._output_index = self.DeclareDiscreteState(n)
        self._diag_index = self.DeclareDiscreteState(engine.diagnostics_size)
        self.DeclareInitializationDiscreteUpdateEvent(self._Initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._Update)
        self._output_port = self.DeclareStateOutputPort(output, self._output_index)
        self._diag_port = self.DeclareStateOutputPort("diagnostics", self._diag_index)

    # ---- what it was built with ----------------------------------------

    @property
    def engine(self) -> FilterEngine:
        """The filter's computation, callable with no diagram."""
        return self._engine

    @property
    def barriers(self) -> list:
        return list(self._barriers)

    @property
    def schedule(self) -> GainSchedule:
        return self._engine.schedule

    def get_diagnostics_output_port(self) -> OutputPort:
        return self._diag_port

    def diagnostics_slices(self) -> dict[str, slice]:
        """Where each named quantity sits in the ``diagnostics`` vector."""
        return dict(self._slices)

    # ---- timing -------------------------------------------------------

    def tick_durations_s(self, context: Context) -> np.ndarray:
        """Wall-clock duration of every tick computed so far in ``context``.

        Needs ``record_timing=True``; raises ConfigurationError otherwise.
        Ticks of a filter without barriers are not timed.
        """
        return np.array(self._Timer(context).seconds)

    def tick_phases_s(self, context: Context) -> dict[str, np.ndarray]:
        """Per tick, the seconds spent in each part of the tick.

        Keys: ``robot_terms`` (M, bias, p, J, Jdot v), ``barrier_rows``,
        ``qp_update`` (the nominal, the coefficient updates and the rows'
        slack), ``qp_solve`` (the solver calls; 0 when the nominal met every
        row) and ``output`` (the output, the fallback and the diagnostics).
        Per tick they sum to :meth:`tick_durations_s`. Needs
        ``record_timing=True``; raises ConfigurationError otherwise.
        """
        return self._Timer(context).phases_by_name()

    def _Timer(self, context):
        if not self._engine.record_timing:
            raise ConfigurationError(
                f"this {type(self).__name__} does not record its tick timings; "
                "construct it with record_timing=True"
            )
        return self._workspace.Eval(context).timer

    # ---- the tick -------------------------------------------------------

    def _ContextRows(self, context: Context | None):
        """The rows of ``context`` (its parameters and motion inputs), or as
        built without one."""
        if context is None:
            if self._motion_ports:
                raise ConfigurationError(
                    f"CalcRows of a {type(self).__name__} needs the filter's "
                    "context for its moving obstacles' motion inputs"
                )
            return self._engine.built_rows
        self.ValidateContext(context)
        self._CheckMotionConnected(context)
        return self._EvalRows(context)

    def _RaiseNonFinite(self, context, ports_and_values) -> None:
        """Raises naming the first port whose value is not finite (the tick
        calls it when a value's sum is not finite)."""
        for port, value in ports_and_values:
            if not np.all(np.isfinite(value)):
                raise NonFiniteSignalError(
                    f"{type(self).__name__}: input port '{port.get_name()}' "
                    f"holds non-finite values {np.asarray(value).tolist()} at "
                    f"t={context.get_time():g} s"
                )

    def _CheckInitialRows(self, h) -> None:
        unsafe = [
            f"{self._barriers[i].label} (h={format_h(self._barriers[i], h[i])})"
            for i in range(self._m)
            if not h[i] > 0
        ]
        if unsafe:
            raise UnsafeInitialStateError(
                "the initial state is not safe: h_i(0) must be > 0 for every "
                "barrier; violated: " + ", ".join(unsafe)
            )

    def SetHeldOutput(self, context, value) -> None:
        """Sets the held output (the state behind the output port) in
        ``context``: the velocity level's last command v_prev, which its
        acceleration bound starts from (for replaying a logged tick)."""
        value = np.asarray(value, dtype=float)
        size = context.get_discrete_state(self._output_index).size()
        if value.shape != (size,) or not np.all(np.isfinite(value)):
            raise ConfigurationError(
                f"the held output must be {size} finite numbers, got {value.tolist()}"
            )
        context.SetDiscreteState(self._output_index, value)

    def _Failures(self, context) -> float:
        return context.get_discrete_state(self._diag_index).GetAtIndex(
            self._failures_index
        )

    def _Store(self, discrete_state: DiscreteValues, result) -> EventStatus:
        discrete_state.set_value(self._output_index, result.output)
        discrete_state.set_value(self._diag_index, result.diagnostics)
        return EventStatus.Succeeded()


def read_optional(context, port, owner: str):
    """An optional input port's value, or None when it is not connected;
    raises if it is not finite."""
    if not port.HasValue(context):
        return None
    value = port.Eval(context)
    if not math.isfinite(value.sum()) and not np.all(np.isfinite(value)):
        raise NonFiniteSignalError(
            f"{owner}: input port '{port.get_name()}' holds non-finite "
            f"values {value.tolist()} at t={context.get_time():g} s"
        )
    return value
