"""The momentum observer (ptsf_drake/disturbance.py) against the physics.

- Exact model, no disturbance: the estimate is zero to round-off along a
  trajectory of Drake's discrete plant (it integrates exactly the balance the
  observer uses), for the planar arm and for Baxter; on a continuous plant
  it is the stated O(h) quadrature error, and halving h halves it.
- An unknown constant joint torque: the error is exactly ``(1 - L h)^k d``.
- An unknown payload on Baxter: the true d is computed independently (the
  model's inverse dynamics minus the payload-carrying plant's, at the
  realized acceleration) and the estimate is that d passed through the
  stated recursion ``r_k = (1 - L h) r_(k-1) + L h d_k``.
- The observer's implicit C' v (and so its momentum derivative) against a
  finite-difference gradient of the kinetic energy.
- Velocity noise enters r with the stated standard deviation.
"""

import numpy as np
import pytest
from conftest import add_planar_arm, make_planar_arm
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

from ptsf_drake.baxter.diagram import AddPayload
from ptsf_drake.baxter.model import AddBaxterRightArm, MakeBaxterPlant
from ptsf_drake.baxter.scenario import Q_START
from ptsf_drake.disturbance import DisturbanceObserver
from ptsf_drake.errors import ConfigurationError, NonFiniteSignalError
from ptsf_drake.robot_terms import RobotTerms

H = 1e-3


class HeldTorque(LeafSystem):
    """u_k = G_model(q) + PD to q_hold + a sinusoid, held between ticks."""

    def __init__(self, model: MultibodyPlant, q_hold, period_s=H, amplitude=0.5):
        super().__init__()
        self._model, self._ctx = model, model.CreateDefaultContext()
        n = model.num_velocities()
        self._n, self._q_hold, self._amp = n, np.asarray(q_hold), amplitude
        self._x = self.DeclareVectorInputPort("state", 2 * n)
        s = self.DeclareDiscreteState(n)
        self.DeclareInitializationDiscreteUpdateEvent(self._Update)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._Update)
        self.DeclareStateOutputPort("u", s)

    def _Update(self, context, discrete_state):
        x, t, n = self._x.Eval(context), context.get_time(), self._n
        self._model.SetPositionsAndVelocities(self._ctx, x)
        M = self._model.CalcMassMatrix(self._ctx)
        g = -self._model.CalcGravityGeneralizedForces(self._ctx)
        wiggle = self._amp * np.sin(3.0 * np.arange(1, n + 1) * t)
        pd = 20.0 * (self._q_hold - x[:n]) - 3.0 * x[n:]
        discrete_state.get_mutable_vector(0).SetFromVector(g + M @ (pd + wiggle))


def run_loop(plant, model, q0, *, gain, duration_s, d_const=None, period_s=H):
    """Simulates ``plant`` (finalized, in no diagram yet) driven by HeldTorque;
    the observer on ``model``. Returns (t, x, u, r) per tick."""
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    src = builder.AddSystem(HeldTorque(model, q0, period_s))
    dut = builder.AddSystem(
        DisturbanceObserver(plant=model, gain_per_s=gain, period_s=period_s)
    )
    state = plant.get_state_output_port()
    builder.Connect(state, src.GetInputPort("state"))
    builder.Connect(src.GetOutputPort("u"), plant.get_actuation_input_port())
    builder.Connect(src.GetOutputPort("u"), dut.get_applied_torque_input_port())
    builder.Connect(state, dut.get_state_input_port())
    if d_const is not None:
        d = builder.AddSystem(ConstantVectorSource(np.asarray(d_const, float)))
        builder.Connect(
            d.get_output_port(), plant.get_applied_generalized_force_input_port()
        )
    logs = [
        LogVectorOutput(port, builder, period_s)
        for port in (
            state,
            src.GetOutputPort("u"),
            dut.get_disturbance_torque_output_port(),
        )
    ]
    simulator = Simulator(builder.Build())
    context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
    plant.SetPositions(context, q0)
    plant.SetVelocities(context, 0.3 * np.ones(plant.num_velocities()))
    if plant.time_step() == 0.0:
        simulator.get_mutable_integrator().set_target_accuracy(1e-10)
        simulator.get_mutable_integrator().set_maximum_step_size(period_s / 4)
    simulator.Initialize()
    simulator.AdvanceTo(duration_s)
    ctx = simulator.get_context()
    t = logs[0].FindLog(ctx).sample_times()
    x, u, r = (log.FindLog(ctx).data().T for log in logs)
    return t, x, u, r


def initialize(dut, context):
    """Runs the initialization events on a standalone context."""
    dut.ExecuteInitializationEvents(context)


def tick(dut, context):
    """One periodic update of a standalone context, as the simulator does it."""
    context.SetDiscreteState(dut.EvalUniquePeriodicDiscreteUpdate(context))


def planar(time_step):
    plant = MultibodyPlant(time_step=time_step)
    add_planar_arm(plant)
    plant.Finalize()
    return plant


# ---- (a) exact model, no disturbance ---------------------------------------


def test_exact_model_gives_zero_estimate_on_the_discrete_planar_arm():
    model = make_planar_arm()
    _, x, u, r = run_loop(planar(H), model, [0.4, -0.7], gain=100.0, duration_s=1.0)
    assert np.ptp(x[:, 2:], axis=0).min() > 0.3  # the arm really moves
    # Round-off only: about 1000 eps of the torques (3.3 N m here).
    assert np.abs(r).max() < 1e-12 * np.abs(u).max()


def test_exact_model_gives_zero_estimate_on_the_discrete_baxter_arm():
    model = MakeBaxterPlant()
    _, x, u, r = run_loop(
        MakeBaxterPlant(time_step=H),
        model,
        np.array(Q_START),
        gain=100.0,
        duration_s=0.5,
    )
    assert np.ptp(x[:, 7:], axis=0).min() > 0.05
    assert np.abs(u).max() > 20.0  # gravity at s1
    assert np.abs(r).max() < 1e-12 * np.abs(u).max()  # round-off


def test_on_a_continuous_plant_the_estimate_is_the_stated_o_h_error():
    """dbar - d = -(h/2) (d(C v + G)/dt + Mdot vdot) + O(h^2)."""
    model = make_planar_arm()
    terms = RobotTerms(model)
    errors = []
    for h in (2e-3, 1e-3):
        dut = DisturbanceObserver(plant=model, gain_per_s=0.5 / h, period_s=h)
        t, x, u, r = run_loop(
            planar(0.0), model, [0.4, -0.7], gain=0.5 / h, duration_s=0.4, period_s=h
        )
        # On a continuous plant, log row k's torque is the one applied over
        # [t_(k-1), t_k] (on the discrete plant: row k-1's, see run_loop).
        dbar = np.array(
            [dut.CalcResidual(x[k - 1], x[k], u[k]) for k in range(1, t.size)]
        )
        b, M = [], []
        for xk in x:
            terms.UpdateFromState(xk, kinematics=False)
            b.append(terms.bias - terms.damping * xk[2:])
            M.append(terms.M.copy())
        dv = np.diff(x[:, 2:], axis=0)
        predicted = -0.5 * np.diff(b, axis=0) - 0.5 * np.einsum(
            "kij,kj->ki", np.diff(M, axis=0), dv / h
        )
        assert np.abs(dbar - predicted).max() < 0.01 * np.abs(predicted).max()
        errors.append(np.abs(dbar).max())
        # The system: its tick at t_0 saw the initial state again and skipped;
        # the tick at t_j filtered dbar_j (x_(j-1) -> x_j) and shows in row j+1.
        filtered = np.zeros_like(r)
        for k in range(2, t.size):
            filtered[k] = 0.5 * filtered[k - 1] + 0.5 * dbar[k - 2]
        np.testing.assert_allclose(r, filtered, rtol=0, atol=1e-12)
    assert 1.8 < errors[0] / errors[1] < 2.2  # first order in h


# ---- (b) an unknown disturbance --------------------------------------------


def test_constant_joint_torque_error_decays_as_stated():
    model, L = make_planar_arm(), 80.0
    d = np.array([0.7, -0.3])
    t, _, _, r = run_loop(
        planar(H), model, [0.4, -0.7], gain=L, duration_s=0.3, d_const=d
    )
    k = np.arange(t.size)[:, None]
    # Log row k holds r after k ticks: e_k = (1 - L h)^k d (exact recursion).
    np.testing.assert_allclose(d - r, (1.0 - L * H) ** k * d, atol=1e-10)
    assert np.abs(d - r[-1]).max() < 1e-6 * np.abs(d).max()


def baxter_with_payload(mass_kg, time_step):
    plant = MultibodyPlant(time_step=time_step)
    AddBaxterRightArm(plant)
    AddPayload(plant, mass_kg)
    plant.Finalize()
    return plant


def test_unknown_payload_estimate_is_the_true_d_through_the_stated_recursion():
    L, mass = 50.0, 0.3
    model = MakeBaxterPlant()
    t, x, _, r = run_loop(
        baxter_with_payload(mass, H),
        model,
        np.array(Q_START),
        gain=L,
        duration_s=0.6,
    )
    # The true d, independently: M vdot + C v + G + D v = B u + d on the model
    # and the same with the payload's terms on the truth, so d is the model's
    # inverse dynamics minus the truth's, at the realized acceleration (at
    # the start of each step, as the discrete plant integrates it).
    truth = RobotTerms(baxter_with_payload(mass, 0.0))
    mine = RobotTerms(model)
    d = np.zeros_like(r)
    for k in range(1, t.size):
        a = (x[k, 7:] - x[k - 1, 7:]) / H
        d[k] = mine.InverseDynamicsFromState(
            x[k - 1], a
        ) - truth.InverseDynamicsFromState(x[k - 1], a)
    assert np.abs(d[1:]).max(axis=0)[1] > 1.0  # the payload's weight at s1
    predicted = np.zeros_like(r)
    for k in range(1, t.size):
        predicted[k] = (1 - L * H) * predicted[k - 1] + L * H * d[k]
    np.testing.assert_allclose(r, predicted, atol=1e-8)
    # The error dynamics: e_k = (1 - L h) (e_(k-1) + d_k - d_(k-1)).
    e, a = d - r, 1.0 - L * H
    np.testing.assert_allclose(e[2:], a * (e[1:-1] + np.diff(d[1:], axis=0)), atol=1e-8)
    # and the stated bound: |e_k| <= a^(k-1) |e_1| + a / (1 - a) max |d_j - d_(j-1)|.
    k = np.arange(1, t.size)[:, None]
    lag = a / (1.0 - a) * np.abs(np.diff(d[1:], axis=0)).max(axis=0)
    bound = a ** (k - 1) * np.abs(e[1]) + lag
    assert np.all(np.abs(e[1:]) <= bound + 1e-9)
    assert np.abs(e[-1]).max() < 0.05 * np.abs(d[1:]).max()  # it converged


# ---- (c) internal terms -----------------------------------------------------


def kinetic_energy_gradient(plant, q, v, step=1e-6):
    """C(q, v)' v = (1/2) d(v' M(q) v)/dq, by central differences."""
    ctx = plant.CreateDefaultContext()
    grad = np.zeros_like(q)
    for i in range(q.size):
        e = np.zeros_like(q)
        e[i] = step
        vals = []
        for sign in (1.0, -1.0):
            plant.SetPositions(ctx, q + sign * e)
            vals.append(v @ plant.CalcMassMatrix(ctx) @ v)
        grad[i] = 0.25 * (vals[0] - vals[1]) / step
    return grad


@pytest.mark.parametrize("arm", ["planar", "baxter"])
def test_residual_is_the_momentum_observers_with_c_transpose_v(arm, rng):
    """On a path q(t) = q0 + t v with u = 0, v constant, the observer's
    residual equals the generalized-momentum residual
    ``(p_k - p_(k-1))/h - (B u + C' v - G - D v)`` with C' v from the kinetic
    energy's gradient, up to O(h) (the discrete form of C' v)."""
    model = make_planar_arm() if arm == "planar" else MakeBaxterPlant()
    n = model.num_velocities()
    q0, v = rng.uniform(-1.0, 1.0, n), rng.uniform(-1.0, 1.0, n)
    ctx = model.CreateDefaultContext()
    D = RobotTerms(model).damping
    diffs = []
    for h in (1e-3, 5e-4, 2.5e-4):
        dut = DisturbanceObserver(plant=model, gain_per_s=1.0 / h, period_s=h)
        x0, x1 = np.r_[q0, v], np.r_[q0 + h * v, v]
        mine = dut.CalcResidual(x0, x1, np.zeros(n))
        p = []
        for x in (x0, x1):
            model.SetPositionsAndVelocities(ctx, x)
            p.append(model.CalcMassMatrix(ctx) @ v)
        model.SetPositionsAndVelocities(ctx, x0)
        g = model.CalcGravityGeneralizedForces(ctx)  # = -G
        CTv = kinetic_energy_gradient(model, q0, v)
        momentum = (p[1] - p[0]) / h - (CTv + g - D * v)
        diffs.append(np.abs(mine - momentum).max())
        assert diffs[-1] < 0.05 * max(1.0, np.abs(CTv).max())
    assert 1.8 < diffs[0] / diffs[1] < 2.2 and 1.8 < diffs[1] / diffs[2] < 2.2


def test_velocity_noise_enters_with_the_stated_standard_deviation():
    """White noise of std sigma on v at a fixed q, u = G: std(r_j) =
    L_j sigma ||M_j|| sqrt(2 / (2 - L_j h)), against sqrt(2) sigma ||M_j|| / h
    for the raw residual that differences v."""
    model = make_planar_arm()
    L, sigma, N = np.array([100.0, 400.0]), 0.02, 20000
    dut = DisturbanceObserver(plant=model, gain_per_s=L, period_s=H)
    ctx = dut.CreateDefaultContext()
    q = np.array([0.4, -0.7])
    pctx = model.CreateDefaultContext()
    model.SetPositions(pctx, q)
    M = model.CalcMassMatrix(pctx)
    dut.get_applied_torque_input_port().FixValue(
        ctx, -model.CalcGravityGeneralizedForces(pctx)
    )
    noise = np.random.default_rng(7).normal(0.0, sigma, (N, 2))
    state = dut.get_state_input_port()
    state.FixValue(ctx, np.r_[q, noise[0]])
    initialize(dut, ctx)
    r = np.zeros((N, 2))
    for k in range(1, N):
        state.FixValue(ctx, np.r_[q, noise[k]])
        tick(dut, ctx)
        r[k] = dut.get_disturbance_torque_output_port().Eval(ctx)
    row = np.linalg.norm(M, axis=1)
    expected = L * sigma * row * np.sqrt(2.0 / (2.0 - L * H))
    np.testing.assert_allclose(r[200:].std(axis=0), expected, rtol=0.04)
    raw = np.sqrt(2.0) * sigma * row / H
    assert np.all(r[200:].std(axis=0) < 0.5 * raw)


# ---- validation -------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gain_per_s": 0.0}, r"gain_per_s=0.0 must be in \(0, 1/period_s\]"),
        ({"gain_per_s": -5.0}, "gain_per_s=-5.0"),
        ({"gain_per_s": 1500.0}, r"\(0, 1000\] 1/s"),
        ({"gain_per_s": float("nan")}, "gain_per_s=nan"),
        ({"gain_per_s": [10.0, 20.0, 30.0]}, "one number or 2"),
        ({"gain_per_s": "fast"}, "must be a number"),
        ({"gain_per_s": 10.0, "period_s": 0.0}, "period_s=0.0 must be finite"),
        ({"gain_per_s": 10.0, "period_s": float("inf")}, "period_s=inf"),
    ],
)
def test_bad_parameters_are_refused_naming_the_value(planar_arm, kwargs, message):
    with pytest.raises(ConfigurationError, match=message):
        DisturbanceObserver(plant=planar_arm, **kwargs)


def test_deadbeat_gain_is_allowed_and_is_the_last_residual(planar_arm):
    dut = DisturbanceObserver(plant=planar_arm, gain_per_s=1000.0, period_s=H)
    ctx = dut.CreateDefaultContext()
    x0, x1, u = (
        np.array([0.1, 0.2, 0.3, -0.1]),
        np.array([0.1, 0.2, 0.5, 0.0]),
        [
            1.0,
            2.0,
        ],
    )
    dut.get_state_input_port().FixValue(ctx, x0)
    dut.get_applied_torque_input_port().FixValue(ctx, u)
    initialize(dut, ctx)
    dut.get_state_input_port().FixValue(ctx, x1)
    tick(dut, ctx)
    np.testing.assert_allclose(
        dut.get_disturbance_torque_output_port().Eval(ctx),
        dut.CalcResidual(x0, x1, u),
        rtol=1e-12,
    )


def test_non_finite_inputs_are_refused(planar_arm):
    dut = DisturbanceObserver(plant=planar_arm, gain_per_s=10.0, period_s=H)
    ctx = dut.CreateDefaultContext()
    dut.get_state_input_port().FixValue(ctx, [0.1, 0.2, 0.3, -0.1])
    dut.get_applied_torque_input_port().FixValue(ctx, [1.0, np.nan])
    initialize(dut, ctx)
    dut.get_state_input_port().FixValue(ctx, [0.1, 0.2, 0.4, -0.1])
    with pytest.raises(NonFiniteSignalError, match="'applied_torque'"):
        tick(dut, ctx)
    dut.get_state_input_port().FixValue(ctx, [0.1, np.inf, 0.4, -0.1])
    with pytest.raises(NonFiniteSignalError, match="'state'"):
        tick(dut, ctx)
