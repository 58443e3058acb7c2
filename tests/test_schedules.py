"""Gain schedules: the PTSf's eq. 23 gains, the consistent clip, the ESf."""

import numpy as np
import pytest

from ptsf_drake.errors import ConfigurationError
from ptsf_drake.schedules import ExponentialSchedule, PrescribedTimeSchedule

T, c = 6.0, 1.2


def mu(k, t):
    return (T / (T - t)) ** k


def test_unsaturated_gains_are_eq_23():
    dut = PrescribedTimeSchedule(T=T, c=c, mu2_max=1e9)
    for t in np.linspace(0, 5.9, 30):
        k1, k0 = dut.gains(t)
        assert k1 == pytest.approx(2 * c * mu(2, t), rel=1e-12)
        assert k0 == pytest.approx(c * mu(3, t) * (2 / T + c * mu(1, t)), rel=1e-12)


@pytest.mark.parametrize("blend", [0.0, 2.5])
def test_clip_is_consistent(blend):
    dut = PrescribedTimeSchedule(T=T, c=c, mu2_max=6.25, blend=blend)
    # mu2 = 6.25 at t = 0.6 T (Section V); the saturation is reached then (hard
    # clip) or slightly later (blend).
    t_hit = 0.6 * T
    if blend == 0:
        assert dut.t_saturation == pytest.approx(t_hit)
    else:
        assert dut.t_saturation > t_hit
    eps = 1e-6
    for t in np.linspace(0, 8, 161):
        m, dm = dut.m(t)
        assert 1.0 <= m <= 6.25 + 1e-12
        if (
            abs(t - dut.t_saturation) > 1e-3
            and abs(t - (T * (1 - 1 / np.sqrt(6.25 - blend / 2)))) > 1e-3
        ):
            fd = (dut.m(t + eps)[0] - dut.m(t - eps)[0]) / (2 * eps)
            assert dm == pytest.approx(fd, rel=1e-5, abs=1e-6)
        k1, k0 = dut.gains(t)
        assert k1 == pytest.approx(2 * c * m)
        assert k0 == pytest.approx(c * dm + (c * m) ** 2)
    # After the clip: the exponential barrier (s + c mu2_max)^2, also past T.
    for t in (dut.t_saturation + 0.01, T, T + 5.0):
        assert dut.gains(t) == pytest.approx((2 * c * 6.25, (c * 6.25) ** 2))


def test_blend_makes_k0_continuous():
    hard = PrescribedTimeSchedule(T=T, c=c, mu2_max=6.25, blend=0.0)
    soft = PrescribedTimeSchedule(T=T, c=c, mu2_max=6.25, blend=2.5)
    ts = np.linspace(3.0, 4.5, 15001)
    jump_hard = np.max(np.abs(np.diff([hard.gains(t)[1] for t in ts])))
    jump_soft = np.max(np.abs(np.diff([soft.gains(t)[1] for t in ts])))
    assert jump_hard > 6.0  # c (2/T) mu3 = 6.25 at the clip
    assert jump_soft < 0.1


def test_exponential_schedule():
    dut = ExponentialSchedule(rho=4.0)
    assert dut.gains(0.0) == (12.0, 32.0)
    assert dut.gains(100.0) == (12.0, 32.0)
    # (s + rho)(s + 2 rho) = s^2 + 3 rho s + 2 rho^2
    k1, k0 = dut.gains(0.0)
    np.testing.assert_allclose(sorted(np.roots([1, k1, k0]).real), [-8.0, -4.0])


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(T=0.0, c=1.0, mu2_max=2.0),
        dict(T=-1.0, c=1.0, mu2_max=2.0),
        dict(T=6.0, c=0.0, mu2_max=2.0),
        dict(T=6.0, c=float("nan"), mu2_max=2.0),
        dict(T=6.0, c=1.0, mu2_max=0.5),
        dict(T=6.0, c=1.0, mu2_max=float("inf")),
        dict(T=6.0, c=1.0, mu2_max=6.25, blend=20.0),
        dict(T="six", c=1.0, mu2_max=6.25),
    ],
)
def test_bad_ptsf_parameters_are_rejected(kwargs):
    with pytest.raises(ConfigurationError):
        PrescribedTimeSchedule(**kwargs)


@pytest.mark.parametrize("rho", [0.0, -1.0, float("inf"), None])
def test_bad_rho_is_rejected(rho):
    with pytest.raises(ConfigurationError, match="rho"):
        ExponentialSchedule(rho=rho)


# ---- relative degree 1: hdot + alpha(t) h >= 0 (velocity_filter.py) ----------


@pytest.mark.parametrize("blend", [0.0, 2.5])
def test_first_order_bound_is_the_equality_solution(blend):
    """With hdot = -alpha(t) h, ln h follows ``-int_0^t alpha`` (integrated
    numerically) and, before the saturation, ``c T (1 - mu1(t))`` (eq. 32 at
    relative degree 1); past the saturation alpha = c mu2_max, also past T."""
    from scipy.integrate import quad, solve_ivp

    dut = PrescribedTimeSchedule(T=T, c=c, mu2_max=6.25, blend=blend)
    h0 = 0.3
    ts = np.linspace(0.0, T + 2.0, 81)
    sol = solve_ivp(
        lambda t, y: [-dut.first_order_gain(t) * y[0]],
        (0.0, ts[-1]),
        [h0],
        t_eval=ts,
        rtol=1e-12,
        atol=1e-300,
        max_step=0.01,
    )
    log_h = np.log(sol.y[0])
    log_bound = np.log([dut.first_order_bound(t, h0) for t in ts])
    # ln h spans ~ -c mu2_max * 2.4 s = -18; the integration error is ~1e-9
    # of that range.
    assert np.max(np.abs(log_h - log_bound)) < 1e-8 * np.ptp(log_h)
    t0 = T * (1 - 1 / np.sqrt(6.25 - blend / 2))  # the blend starts
    for t in ts[::8]:
        kinks = [s for s in (t0, dut.t_saturation) if s < t]
        integral = quad(dut.first_order_gain, 0.0, t, limit=200, points=kinks or None)
        assert dut.first_order_integral(t) == pytest.approx(integral[0], rel=1e-10)
    for t in np.linspace(0.0, t0, 12):
        assert dut.first_order_bound(t, h0) == pytest.approx(
            h0 * np.exp(c * T * (1 - mu(1, t))), rel=1e-12
        )
    for t in (dut.t_saturation + 0.1, T, T + 3.0):
        assert dut.first_order_gain(t) == pytest.approx(c * 6.25, rel=1e-15)
    assert dut.first_order_gain_max == c * 6.25


def test_first_order_gain_unsaturated_is_c_mu2():
    dut = PrescribedTimeSchedule(T=T, c=c, mu2_max=1e6)
    for t in np.linspace(0, 5.99, 40):
        assert dut.first_order_gain(t) == pytest.approx(c * mu(2, t), rel=1e-13)
        assert dut.first_order_integral(t) == pytest.approx(
            c * T * (mu(1, t) - 1), rel=1e-12
        )


def test_esf_first_order_gain_is_rho():
    dut = ExponentialSchedule(rho=4.0)
    assert dut.first_order_gain(2.0) == 4.0
    assert dut.first_order_gain_max == 4.0
    assert dut.first_order_bound(1.5, 2.0) == pytest.approx(2.0 * np.exp(-6.0))
