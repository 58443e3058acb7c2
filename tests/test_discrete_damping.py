"""The filter on a discrete plant: eqs. 27-28 with ``M + h D``.

Drake's discrete ``MultibodyPlant`` integrates the joint damping D implicitly,
``(M + h D) v+ = M v + h (B tau - C v - G - D v)``: the acceleration it
realises responds to torque through ``(M + h D)^-1``. Checked against Drake
itself: one filter tick, one plant step; the acceleration ``(v+ - v) / h``
of Baxter's right arm (w2: ``h D / m`` = 1.2 at 1 ms) is the one the filter's
QP chose, the nominal with the guarded joint's row met with equality.
"""

import numpy as np
import pytest
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator

import ptsf_drake as ptsf
from ptsf_drake.baxter.model import AddBaxterRightArm
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import RobotTerms
from ptsf_drake.testing import FilterHarness

H_S = 1e-3
Q = np.array([-0.3975, -0.5221, 0.8921, 1.2749, -0.8152, 1.1863, -0.5399])
W2 = 6  # right_w2's index
SCHEDULE = ptsf.ExponentialSchedule(rho=4.0)


def _baxter(time_step: float) -> MultibodyPlant:
    plant = MultibodyPlant(time_step=time_step)
    AddBaxterRightArm(plant)
    plant.Finalize()
    return plant


def _w2_limit() -> ptsf.JointLimitBarrier:
    # 0.05 rad above w2, which moves up at 1 rad/s: the row binds.
    return ptsf.JointLimitBarrier(joint="right_w2", side="upper", limit=Q[W2] + 0.05)


def _state(rng):
    v = 0.3 * rng.standard_normal(7)
    v[W2] = 1.0
    return v


def _realized_acceleration(tau, v) -> np.ndarray:
    """``(v+ - v) / h`` of one step of the discrete Baxter arm from (Q, v)."""
    plant = _baxter(H_S)
    context = plant.CreateDefaultContext()
    plant.SetPositionsAndVelocities(context, np.r_[Q, v])
    plant.get_actuation_input_port().FixValue(context, tau)
    Simulator(plant, context).AdvanceTo(H_S)
    return (plant.GetVelocities(context) - v) / H_S


def _expected(model, v, tau_nom, h_s):
    """The nominal acceleration a plant of step h_s realises, with w2's row
    (``nu_w2 >= -k1 hdot - k0 h``) met with equality: the QP's solution."""
    terms = RobotTerms(model).Update(Q, v)
    nu = np.linalg.solve(terms.M + h_s * np.diag(terms.damping), tau_nom - terms.bias)
    nu[W2] = _w2_bound(v)
    return nu


def _w2_bound(v) -> float:
    """The largest w2 acceleration its row allows: h = limit - q = 0.05 rad,
    hdot = -v_w2, and ``hddot + k1 hdot + k0 h >= 0`` (eq. 58)."""
    k1, k0 = SCHEDULE.gains(0.0)
    return k0 * 0.05 - k1 * v[W2]


@pytest.mark.parametrize("model_step", [0.0, H_S], ids=["continuous", "discrete"])
def test_one_step_of_the_discrete_plant_realises_the_filters_acceleration(
    rng, model_step
):
    """A continuous model with ``implicit_damping_step_s=h``, or the discrete
    plant itself (the default h = its time step): the plant's acceleration is
    the QP's, to round-off; with M alone (h = 0) w2 would get 1 / (1 + 1.2)
    of its change."""
    model = _baxter(model_step)
    v = _state(rng)
    terms = RobotTerms(model).Update(Q, v)
    tau_nom = terms.bias + terms.M @ np.full(7, 5.0)  # pushes w2 up
    options = {} if model_step else {"implicit_damping_step_s": H_S}
    dut = ptsf.SafetyFilter(
        plant=model, barriers=[_w2_limit()], schedule=SCHEDULE, **options
    )
    harness = FilterHarness(dut)
    values = harness.Tick(0.0, Q, v, tau_nom)
    assert harness.diagnostics(values)["active"][0] == 1.0
    tau = harness.safe_torque(values)
    realized = _realized_acceleration(tau, v)
    expected = _expected(model, v, tau_nom, H_S)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(realized, expected, rtol=0, atol=1e-9 * scale)


def test_the_nominal_acceleration_input_gives_the_same_torque(rng):
    """With ``nominal_acceleration`` connected (nu_nom of the model's M, the
    input's contract), the filter converts it to the acceleration the discrete
    plant realises: the same safe torque as from tau_nom alone."""
    model = _baxter(0.0)
    v = _state(rng)
    terms = RobotTerms(model).Update(Q, v)
    nu_nom = np.full(7, 5.0)
    tau_nom = terms.bias + terms.M @ nu_nom
    torques = []
    for given in (None, nu_nom):
        dut = ptsf.SafetyFilter(
            plant=model,
            barriers=[_w2_limit()],
            schedule=SCHEDULE,
            implicit_damping_step_s=H_S,
        )
        harness = FilterHarness(dut)
        torques.append(harness.safe_torque(harness.Tick(0.0, Q, v, tau_nom, given)))
    scale = np.abs(torques[0]).max()
    np.testing.assert_allclose(torques[1], torques[0], rtol=0, atol=1e-9 * scale)


def test_a_continuous_model_keeps_the_papers_mass_matrix(rng):
    """Default on a continuous model: eq. 28 with M (h = 0), the paper's."""
    model = _baxter(0.0)
    v = _state(rng)
    terms = RobotTerms(model).Update(Q, v)
    tau_nom = terms.bias + terms.M @ np.full(7, 5.0)
    taus = []
    for options in ({}, {"implicit_damping_step_s": 0.0}):
        dut = ptsf.SafetyFilter(
            plant=model, barriers=[_w2_limit()], schedule=SCHEDULE, **options
        )
        harness = FilterHarness(dut)
        taus.append(harness.safe_torque(harness.Tick(0.0, Q, v, tau_nom)))
    np.testing.assert_array_equal(taus[0], taus[1])
    nu = np.full(7, 5.0)
    nu[W2] = _w2_bound(v)
    np.testing.assert_allclose(
        taus[0], terms.bias + terms.M @ nu, rtol=0, atol=1e-9 * np.abs(taus[0]).max()
    )


@pytest.mark.parametrize("step", [-1e-3, float("nan"), float("inf"), "1e-3", True])
def test_a_bad_damping_step_is_refused(step):
    with pytest.raises(ConfigurationError, match="implicit_damping_step_s"):
        ptsf.SafetyFilter(
            plant=_baxter(0.0),
            barriers=[_w2_limit()],
            schedule=SCHEDULE,
            implicit_damping_step_s=step,
        )
