"""The prescribed-time computed-torque controller (the paper's ref. [18]).

With ``e = q - q_d`` and a gain schedule (k1, k0) (``schedules.py``)::

    nu  = qdd_d - k1(t) edot - k0(t) e,
    tau = M(q) nu + C(q, v) v + G(q) + F(v)            (eq. 1 inverted)

For the prescribed-time schedule with gain k, ``k1 = 2 k m`` and
``k0 = k dm/dt + k^2 m^2``: then ``edot + k m e`` decays like the filter's y2,
and the tracking error goes to zero by T (to ``exp(-k mu2_max (t - t_sat))``
after the saturation of m). The same saturation as the filter's is used, so
neither introduces a gain jump the other does not have.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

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
        output_ports:
        - torque

    The output has direct feedthrough; it is evaluated at the filter's (or a
    zero-order hold's) sample times only.

    Args:
        plant: the controller's model (finalized, fully actuated).
        schedule: the error-dynamics gains, usually
            ``PrescribedTimeSchedule(T=..., c=k, mu2_max=...)``.
    """

    def __init__(self, *, plant: MultibodyPlant, schedule: GainSchedule):
        super().__init__()
        self._schedule = schedule
        model = RobotTerms(plant)
        n = model.nv
        self._n = n
        self._state_port = self.DeclareVectorInputPort("state", 2 * n)
        self._q_d_port = self.DeclareVectorInputPort("q_desired", n)
        self._v_d_port = self.DeclareVectorInputPort("v_desired", n)
        self._vdot_d_port = self.DeclareVectorInputPort("vdot_desired", n)
        self._terms = self.DeclareCacheEntry(
            "robot_terms",
            ValueProducer(
                allocate=lambda: AbstractValue.Make(RobotTerms(plant)),
                calc=self._CalcTerms,
            ),
            {self._state_port.ticket()},
        )
        self._torque_port = self.DeclareVectorOutputPort(
            "torque", n, self._CalcTorque
        )

    def _CalcTerms(self, context, value: AbstractValue):
        x = self._state_port.Eval(context)
        value.get_mutable_value().Update(x[: self._n], x[self._n :], kinematics=False)

    def CalcAcceleration(self, t, q, v, q_d, v_d, vdot_d) -> np.ndarray:
        """The commanded acceleration nu of the error dynamics."""
        k1, k0 = self._schedule.gains(t)
        return vdot_d - k1 * (v - v_d) - k0 * (q - q_d)

    def _CalcTorque(self, context, output: BasicVector):
        x = self._state_port.Eval(context)
        n = self._n
        nu = self.CalcAcceleration(
            context.get_time(),
            x[:n],
            x[n:],
            self._q_d_port.Eval(context),
            self._v_d_port.Eval(context),
            self._vdot_d_port.Eval(context),
        )
        terms = self._terms.Eval(context)
        output.SetFromVector(terms.actuation_inverse @ (terms.M @ nu + terms.bias))

    def get_state_input_port(self):
        return self._state_port

    def get_torque_output_port(self):
        return self._torque_port
