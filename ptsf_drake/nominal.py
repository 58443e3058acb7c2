"""The prescribed-time computed-torque controller (the paper's ref. [18]).

With ``e = q - q_d`` and a gain schedule (k1, k0) (``schedules.py``)::

    nu  = qdd_d - k1(t) edot - k0(t) e,
    tau = M(q) nu + C(q, v) v + G(q) + F(v) [- dhat]   (eq. 1 inverted)

(``dhat``: an estimate of the torque the model lacks, on the optional
``disturbance_torque`` input.)

For the prescribed-time schedule with gain k, ``k1 = 2 k m`` and
``k0 = k dm/dt + k^2 m^2``: then ``edot + k m e`` decays like the filter's y2,
and the tracking error goes to zero by T (to ``exp(-k mu2_max (t - t_sat))``
after the saturation of m). The same saturation as the filter's is used, so
neither introduces a gain jump the other does not have.
"""

import time
from array import array

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import RobotTerms
from ptsf_drake.schedules import GainSchedule


class PrescribedTimeController(LeafSystem):
    """Computed torque with time-varying gains, tracking a joint reference.

    .. pydrake_system::

        name: PrescribedTimeController
        input_ports:
        - state
        - q_desired
        - v_desired
        - vdot_desired
        - desired (optional)
        - disturbance_torque (optional)
        output_ports:
        - torque
        - acceleration

    ``acceleration`` is the commanded nu of the error dynamics and ``torque``
    is ``B^-1 (M nu + C v + G + F)``; a ``SafetyFilter`` on the same model may
    take ``acceleration`` as its ``nominal_acceleration`` and skip eq. 27. The
    outputs have direct feedthrough; they are evaluated at the filter's (or a
    zero-order hold's) sample times only.

    ``desired`` (optional): ``(q_desired, v_desired, vdot_desired)`` in one
    vector (3n, ``ParabolicReference``'s ``desired``). When connected it is
    used instead of the three inputs (leave those unconnected): one port
    evaluation a tick instead of three, the same numbers.

    ``disturbance_torque`` (optional): an estimate dhat of the generalized
    force d the model lacks (``M vdot + C v + G + F = B tau + d``), e.g. a
    ``DisturbanceObserver``'s output. When connected, ``torque`` is ``B^-1
    (M nu + C v + G + F - dhat)``, so that the arm accelerates by nu up to
    ``M^-1 (d - dhat)``; unconnected, it is the model's torque, bit for bit.

    Args:
        plant: the controller's model (finalized, fully actuated).
        schedule: the error-dynamics gains, usually
            ``PrescribedTimeSchedule(T=..., c=k, mu2_max=...)``.
        record_timing: record the wall time of every torque evaluation and
            of its phases (:meth:`tick_durations_s`, :meth:`tick_phases_s`;
            24 bytes each). Off by default, so that memory stays bounded.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        schedule: GainSchedule,
        record_timing: bool = False,
    ):
        super().__init__()
        self._schedule = schedule
        self._record_timing = bool(record_timing)
        model = RobotTerms(plant)
        n = model.nv
        self._n = n
        self._actuation_is_identity = bool(np.array_equal(model.actuation, np.eye(n)))
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._q_d_port = self.DeclareVectorInputPort("q_desired", n)
        self._v_d_port = self.DeclareVectorInputPort("v_desired", n)
        self._vdot_d_port = self.DeclareVectorInputPort("vdot_desired", n)
        self._desired_port = self.DeclareVectorInputPort("desired", 3 * n)
        self._dhat_port = self.DeclareVectorInputPort("disturbance_torque", n)
        # Scratch (a controller-side plant context), not a function of the
        # inputs: the torque port is evaluated once per sample.
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(
                    _Workspace(plant, self._record_timing)
                ),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        self._torque_port = self.DeclareVectorOutputPort("torque", n, self._CalcTorque)
        self._acceleration_port = self.DeclareVectorOutputPort(
            "acceleration", n, self._CalcAccelerationOutput
        )

    def CalcAcceleration(self, t, q, v, q_d, v_d, vdot_d) -> np.ndarray:
        """The commanded acceleration nu of the error dynamics."""
        k1, k0 = self._schedule.gains(t)
        return vdot_d - k1 * (v - v_d) - k0 * (q - q_d)

    def _CalcAccelerationOutput(self, context, output: BasicVector):
        x = self._state_port.Eval(context)
        n = self._n
        if self._desired_port.HasValue(context):
            desired = self._desired_port.Eval(context)
            q_d, v_d, vdot_d = desired[:n], desired[n : 2 * n], desired[2 * n :]
        else:
            q_d = self._q_d_port.Eval(context)
            v_d = self._v_d_port.Eval(context)
            vdot_d = self._vdot_d_port.Eval(context)
        ws = self._workspace.Eval(context)
        start = time.perf_counter()
        nu = self.CalcAcceleration(context.get_time(), x[:n], x[n:], q_d, v_d, vdot_d)
        output.SetFromVector(nu)
        ws.acceleration_seconds = time.perf_counter() - start

    def _CalcTorque(self, context, output: BasicVector):
        x = self._state_port.Eval(context)
        nu = self._acceleration_port.Eval(context)  # cached: computed once
        ws = self._workspace.Eval(context)
        clock = time.perf_counter
        start = clock()
        tau = ws.terms.InverseDynamicsFromState(x, nu)  # M nu + C v + G + F
        t_terms = clock()
        if self._dhat_port.HasValue(context):
            tau -= self._dhat_port.Eval(context)  # the estimated d compensated
        if not self._actuation_is_identity:
            tau = ws.terms.actuation_inverse @ tau
        output.SetFromVector(tau)
        if ws.tick_seconds is not None:
            # The tick: nu (without evaluating the inputs) and the torque.
            rest = ws.acceleration_seconds + (clock() - t_terms)
            ws.tick_seconds.append((t_terms - start) + rest)
            ws.tick_phases.extend((t_terms - start, rest))

    def tick_durations_s(self, context) -> np.ndarray:
        """Wall-clock duration of every torque evaluation in ``context``.

        Needs ``record_timing=True``; raises ConfigurationError otherwise.
        """
        return np.array(self._recorded(context).tick_seconds)

    def tick_phases_s(self, context) -> dict[str, np.ndarray]:
        """Per evaluation: seconds in ``robot_terms`` (the inverse dynamics
        M nu + C v + G + F) and in the ``rest`` (gains, nu, output).

        Needs ``record_timing=True``; raises ConfigurationError otherwise.
        """
        phases = np.array(self._recorded(context).tick_phases).reshape(-1, 2)
        return {"robot_terms": phases[:, 0], "rest": phases[:, 1]}

    def _recorded(self, context):
        if not self._record_timing:
            raise ConfigurationError(
                "this PrescribedTimeController does not record its tick "
                "timings; construct it with record_timing=True"
            )
        return self._workspace.Eval(context)

    def get_state_input_port(self):
        return self._state_port

    def get_disturbance_torque_input_port(self):
        return self._dhat_port

    def get_desired_input_port(self):
        """``(q_desired, v_desired, vdot_desired)`` stacked (3n; optional)."""
        return self._desired_port

    def get_torque_output_port(self):
        return self._torque_port

    def get_acceleration_output_port(self):
        return self._acceleration_port


class _Workspace:
    """Per-context scratch of the controller: a plant context and tick timings."""

    def __init__(self, plant: MultibodyPlant, record_timing: bool):
        self.terms = RobotTerms(plant)
        # With record_timing only: per tick, its seconds and 2 phases (robot
        # terms, rest).
        self.tick_seconds = array("d") if record_timing else None
        self.tick_phases = array("d") if record_timing else None
        self.acceleration_seconds = 0.0
        self._args = (plant, record_timing)

    def __deepcopy__(self, memo):
        return _Workspace(*self._args)


class PrescribedTimeVelocityController(LeafSystem):
    """A joint-velocity nominal with a prescribed-time tracking term.

    .. pydrake_system::

        name: PrescribedTimeVelocityController
        input_ports:
        - state
        - desired
        output_ports:
        - velocity

    With ``e = q - q_d`` and the schedule's relative-degree-1 gain
    ``alpha(t) = GainSchedule.first_order_gain`` (``k m(t)`` for
    ``PrescribedTimeSchedule(c=k)``)::

        v_nom = v_d - alpha(t) e.

    It is the first stage of :class:`PrescribedTimeController`'s error
    dynamics, whose row ``(d/dt + k m)(edot + k m e) = 0`` factors as the
    paper's eq. 12: a velocity-commanded arm that follows ``v_nom`` exactly
    has ``edot + k m e = 0``, so ``e(t) = e(0) exp(k T (1 - mu1(t)))`` until
    m saturates (eq. 32 at relative degree 1; then ``exp(-k mu2_max t)``).
    The output has direct feedthrough from ``state`` (only its positions are
    read) and ``desired`` (``(q_d, v_d, vdot_d)``, 3n, as
    ``ParabolicReference``'s ``desired``; ``vdot_d`` is not used).

    Args:
        num_positions: n.
        schedule: the tracking gains (a :class:`GainSchedule` with a
            ``first_order_gain``).
    """

    def __init__(self, *, num_positions: int, schedule: GainSchedule):
        super().__init__()
        if not (isinstance(num_positions, int) and num_positions > 0):
            raise ConfigurationError(
                f"num_positions={num_positions!r} must be an integer > 0"
            )
        if not isinstance(schedule, GainSchedule):
            raise ConfigurationError(f"schedule={schedule!r} must be a GainSchedule")
        schedule.first_order_gain(0.0)  # raises if it has none
        self._schedule = schedule
        n = self._n = num_positions
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._desired_port = self.DeclareVectorInputPort("desired", 3 * n)
        self._velocity_port = self.DeclareVectorOutputPort(
            "velocity", n, self._CalcVelocity
        )

    def CalcVelocity(self, t, q, q_d, v_d) -> np.ndarray:
        """``v_d - alpha(t) (q - q_d)``."""
        return v_d - self._schedule.first_order_gain(t) * (q - q_d)

    def _CalcVelocity(self, context, output: BasicVector):
        n = self._n
        q = self._state_port.Eval(context)[:n]
        desired = self._desired_port.Eval(context)
        output.SetFromVector(
            self.CalcVelocity(context.get_time(), q, desired[:n], desired[n : 2 * n])
        )

    def get_state_input_port(self):
        return self._state_port

    def get_desired_input_port(self):
        """``(q_desired, v_desired, vdot_desired)`` stacked (3n)."""
        return self._desired_port

    def get_velocity_output_port(self):
        return self._velocity_port
