"""A joint-torque disturbance estimator: the generalized-momentum observer.

The robot's real dynamics differ from the controller's model (eq. 1) by an
unknown generalized force d (a payload, a damping or friction error, ...)::

    M(q) vdot + C(q, v) v + G(q) + D v = B u + d.

The generalized-momentum observer (De Luca and Mattone, ICRA 2003; Haddadin,
De Luca, Albu-Schaeffer, IEEE T-RO 2017) estimates d from q, v, the applied
torque u and the model (M, C, G, D) alone, with no acceleration. In continuous
time, with the momentum ``p = M v`` and ``pdot = B u + d + C' v - G - D v``
(``Mdot = C + C'``)::

    r(t) = L (p(t) - p(0) - integral(B u + C' v - G - D v + r) dt),
    rdot = L (d - r).                                  (first-order error)

Sampled every h (this system), the momentum balance is integrated over each
period ``[t_(k-1), t_k]``. The applied torque is held over the period, and
``integral(D v) = D (q_k - q_(k-1))`` holds exactly. The rest (the momentum
derivative ``Mdot v`` and C v, G) is taken at the period's start::

    dbar_k = [M_(k-1) (v_k - v_(k-1)) + D (q_k - q_(k-1))] / h
             + C_(k-1) v_(k-1) + G_(k-1) - B u_(k-1),           (residual)
    r_k    = (1 - L h) r_(k-1) + L h dbar_k.

Here ``M_(k-1) (v_k - v_(k-1)) = (p_k - p_(k-1)) - (M_k - M_(k-1)) v_k``, and
``(M_k - M_(k-1)) v_k / h - C v`` is the discrete form of the observer's
``C' v``; no C' v (or Mdot) is evaluated separately. The first line and C v +
G are one inverse-dynamics call at the previous state, ``ID(x_(k-1), (v_k -
v_(k-1)) / h) = M_(k-1) (v_k - v_(k-1)) / h + (C v + G + D v)_(k-1)``, so a
tick costs one such call and keeps only ``x_(k-1)``::

    dbar_k = ID(x_(k-1), (v_k - v_(k-1)) / h) + D ((q_k - q_(k-1)) / h - v_(k-1))
             - B u_(k-1).

What it assumes, and the error dynamics it then has:

- the model's M, C, G and D, and that ``applied_torque`` is what the actuators
  received: held constant between ticks (a zero-order hold updated at the
  same ticks, such as a ``SafetyFilter``'s output), so that its value at
  tick k is the torque applied since tick k-1;
- Drake's discrete ``MultibodyPlant`` (stepped at the same period) integrates
  exactly this balance: ``M(q_(k-1)) (v_k - v_(k-1)) = h (B u - C v - G)_(k-1)
  - h D v_k + h d``, ``q_k = q_(k-1) + h v_k``. On it ``dbar_k`` is d held
  over the step, to round-off. On a continuous plant it is d's mean over the
  period plus an O(h) quadrature error, ``-(h/2) (d(C v + G)/dt + Mdot
  vdot)`` to leading order;
- with ``e_k = dbar_k - r_k`` (exact, for any d)::

      e_k = (1 - L h) (e_(k-1) + dbar_k - dbar_(k-1)),

  so a constant d is reached geometrically, ``e_k = (1 - L h)^k e_0``, at the
  continuous rate ``-ln(1 - L h) / h`` (1/s); a varying d leaves
  ``|e_k| <= (1 - L h)^k |e_0| + (1 - L h) / (L h) max |dbar_j - dbar_(j-1)|``
  (about ``|ddot| / L``; 0 for ``L h = 1``, where ``r_k = dbar_k``).
  Subtracted after the hold (``u = u_desired - B^-1 r``, a feedthrough), r_k
  acts over the next period; a system that reads r at its own tick gets
  r_(k-1), one period older.

Velocity noise w (on v only; q is assumed exact). A residual that differences
v, taken alone, carries ``M (w_k - w_(k-1)) / h``. In r the differences
telescope: r's noise is ``L M`` times a low-pass of w, with standard deviation
``L sigma ||M_j|| sqrt(2 / (2 - L h))`` on joint j for white noise of std
sigma (``M_j`` the j-th row of M): a factor ``L h`` below the raw residual's,
the same as the continuous observer's ``L M w``, independent of h. Once
compensated it accelerates the joints by ``M^-1 r``, a low-pass of ``L w``
for a common L.

Choosing L per joint: a torque error e accelerates joint j by about ``e /
m_j`` (``m_j = 1 / (M^-1)_jj``), so light joints need a large L; the noise
torque grows as ``L ||M_j||``, so heavy joints want a small one. A joint whose
model damping exceeds the real one by ``dD`` is fed ``dD v`` of negative
damping by the computed torque; compensated, it stays stable only if L
outruns ``dD / m_j``. ``L h = 1`` on such a joint makes ``r = dbar`` the
damping error itself, for any dD, on a discrete plant.
"""

import math
from collections.abc import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import (
    DiscreteValues,
    EventStatus,
    LeafSystem,
    ValueProducer,
)

from ptsf_drake.errors import ConfigurationError, NonFiniteSignalError
from ptsf_drake.robot_terms import RobotTerms


class DisturbanceObserver(LeafSystem):
    """The generalized-momentum observer, sampled every ``period_s``.

    .. pydrake_system::

        name: DisturbanceObserver
        input_ports:
        - state
        - applied_torque
        output_ports:
        - disturbance_torque

    ``state`` is ``[q; v]`` of the robot; ``applied_torque`` the torque u the
    actuators received (one per actuator, held between ticks);
    ``disturbance_torque`` the estimate r of d in ``M vdot + C v + G + D v =
    B u + d`` (one generalized force per velocity), held in discrete state
    (no direct feedthrough), 0 until the first tick. To compensate d, apply
    ``u = u_desired - B^-1 r`` and feed that same u back to ``applied_torque``.
    The module docstring states the update, its assumptions and its error
    dynamics.

    Args:
        plant: the controller's model: finalized, fully actuated, nq = nv
            (``RobotTerms``), usually continuous.
        gain_per_s: the observer gain L (1/s), one for all joints or one per
            velocity; each must satisfy ``0 < L h <= 1`` (``L h = 1`` is
            deadbeat: r is the last residual; above 1 the error alternates in
            sign, above 2 it diverges).
        period_s: the sampling period h.
    """

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        gain_per_s: float | Sequence[float],
        period_s: float = 1e-3,
    ):
        super().__init__()
        if not (
            isinstance(period_s, int | float)
            and math.isfinite(period_s)
            and period_s > 0
        ):
            raise ConfigurationError(f"period_s={period_s!r} must be finite and > 0")
        terms = RobotTerms(plant)
        n = terms.nv
        try:
            L = np.asarray(gain_per_s, dtype=float)
        except (TypeError, ValueError):
            raise ConfigurationError(
                f"gain_per_s={gain_per_s!r} must be a number or {n} numbers"
            ) from None
        if L.ndim == 0:
            L = np.full(n, float(L))
        if L.shape != (n,):
            raise ConfigurationError(
                f"gain_per_s={gain_per_s!r} must be one number or {n} (one per "
                "velocity)"
            )
        Lh = L * period_s
        if not (np.all(np.isfinite(L)) and np.all(Lh > 0) and np.all(Lh <= 1.0)):
            raise ConfigurationError(
                f"gain_per_s={gain_per_s!r} must be in (0, 1/period_s] = "
                f"(0, {1.0 / period_s:g}] 1/s (0 < L h <= 1 with "
                f"period_s={period_s!r})"
            )
        self.period_s = float(period_s)
        self._inverse_period = 1.0 / self.period_s
        self.gain_per_s = L
        self._Lh = Lh
        self._plant = plant
        self._n = n
        self._B = terms.actuation
        self._B_is_identity = bool(np.array_equal(terms.actuation, np.eye(n)))
        self._D = terms.damping
        # Memory of the last tick k-1: x_(k-1) (2n), and a flag, 1 while the
        # memory holds the initialization's sample.
        self._x_slice = slice(0, 2 * n)
        self._fresh_index = 2 * n
        # Scratch: a model context (not a function of the inputs).
        self._workspace = self.DeclareCacheEntry(
            "workspace",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(RobotTerms(plant)),
                calc=lambda context, value: None,
            ),
            {self.nothing_ticket()},
        )
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._torque_port = self.DeclareVectorInputPort(
            "applied_torque", plant.num_actuated_dofs()
        )
        self._r_index = self.DeclareDiscreteState(n)
        self._mem_index = self.DeclareDiscreteState(self._fresh_index + 1)
        self.DeclareInitializationDiscreteUpdateEvent(self._Initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self.period_s, 0.0, self._Update)
        self._r_port = self.DeclareStateOutputPort("disturbance_torque", self._r_index)

    def get_state_input_port(self):
        return self._state_port

    def get_applied_torque_input_port(self):
        return self._torque_port

    def get_disturbance_torque_output_port(self):
        return self._r_port

    def CalcResidual(
        self, x_prev: np.ndarray, x: np.ndarray, u: np.ndarray
    ) -> np.ndarray:
        """The residual dbar_k (module docstring) from the states at two
        consecutive ticks and the torque u held between them (a fresh model
        context; for tests and analysis)."""
        return self._residual(
            RobotTerms(self._plant),
            np.asarray(x_prev, dtype=float),
            np.asarray(x, dtype=float),
            np.asarray(u, dtype=float),
        )

    def _residual(self, terms: RobotTerms, x_prev, x, u):
        """dbar_k (module docstring) by one inverse-dynamics call at x_prev."""
        n = self._n
        dx_h = (x - x_prev) * self._inverse_period  # ((q_k - q_(k-1)) / h, vdot)
        # M_(k-1) (v_k - v_(k-1)) / h + (C v + G + D v)_(k-1)
        dbar = terms.InverseDynamicsFromState(x_prev, dx_h[n:])
        # + D ((q_k - q_(k-1)) / h - v_(k-1)) - B u
        dbar += self._D * (dx_h[:n] - x_prev[n:])
        dbar -= u if self._B_is_identity else self._B @ u
        return dbar

    def _read_state(self, context):
        x = self._state_port.Eval(context)
        if not math.isfinite(x.sum()):
            self._raise_non_finite(context, "state", x)
        return x

    def _raise_non_finite(self, context, name, value):
        raise NonFiniteSignalError(
            f"DisturbanceObserver: input port '{name}' holds non-finite "
            f"values {np.asarray(value).tolist()} at t={context.get_time():g} s"
        )

    def _Initialize(self, context, discrete_state: DiscreteValues):
        memory = discrete_state.get_mutable_value(self._mem_index)
        memory[self._x_slice] = self._read_state(context)
        memory[self._fresh_index] = 1.0
        return EventStatus.Succeeded()

    def _Update(self, context, discrete_state: DiscreteValues):
        x = self._state_port.Eval(context)
        # The new state arrives holding the current one: x_(k-1) and r_(k-1).
        memory = discrete_state.get_mutable_value(self._mem_index)
        x_prev = memory[self._x_slice]
        if memory[self._fresh_index]:
            memory[self._fresh_index] = 0.0
            if np.array_equal(x, x_prev):
                # The first tick at the initialization's instant, on a plant
                # that has not stepped yet: no period has elapsed.
                return EventStatus.Succeeded()
        u = self._torque_port.Eval(context)
        dbar = self._residual(self._workspace.Eval(context), x_prev, x, u)
        if not math.isfinite(dbar.sum()):  # also proves x and u finite
            for name, value in (("state", x), ("applied_torque", u)):
                if not np.all(np.isfinite(value)):
                    self._raise_non_finite(context, name, value)
        r = discrete_state.get_mutable_value(self._r_index)
        r += self._Lh * (dbar - r)  # r_k of the module docstring
        x_prev[:] = x
        return EventStatus.Succeeded()
