"""Gain schedules of the safety-filter row, for the PTSf and the ESf.

Both filters enforce, for each barrier (errata, "one general form")::

    hddot + k1(t) hdot + k0(t) h >= 0.

The PTSf (paper eqs. 12, 16, 23) uses a time-varying gain m(t) = mu2(t),
``mu_k = (T / (T - t))^k`` (eq. 9), with ``k1 = 2 c m`` and
``k0 = c dm/dt + c^2 m^2``; with ``m = mu2`` this is eq. 23's
``c mu3 (2/T + c mu1)``. The ESf (eq. 58) uses ``k1 = 3 rho``,
``k0 = 2 rho^2``.

The PTSf's mu2 is saturated at ``mu2_max`` the consistent way (errata,
reading 3): the saturated m is used in both gains and its true derivative
in k0, so after the saturation the row is the valid exponential barrier
``(s + c mu2_max)^2`` and safety holds for every t, also past T. With
``blend > 0`` the saturation is C1 (a quadratic blend), which removes the
jump of k0 where the clip starts.

**Relative degree 1** (a velocity-commanded arm, ``velocity_filter.py``).
The first stage of the paper's backstepping (eqs. 12, 14) is the row
``hdot + alpha(t) h >= 0`` with :meth:`GainSchedule.first_order_gain`
``alpha = c m(t)`` (PTSf, the same saturated m) or ``alpha = rho`` (ESf).
Held as an equality it gives ``h(t) = h(0) exp(-int_0^t alpha)``
(:meth:`GainSchedule.first_order_bound`, the lower bound of h whenever the
row holds); before the saturation ``int_0^t c mu2 = c T (mu1(t) - 1)``, so
``h(t) >= h(0) exp(c T (1 - mu1(t)))`` (eq. 32 at relative degree 1). Past
the saturation (so also at and past T) ``alpha = c mu2_max`` is constant:
the row is the exponential barrier ``hdot + c mu2_max h >= 0``, valid for
every t. A command held for a period dt needs ``alpha dt <= 1``
(``docs/velocity.md``): the velocity filter refuses a schedule whose
:attr:`~GainSchedule.first_order_gain_max` times dt exceeds 1, so for the
PTSf ``mu2_max <= 1 / (c dt)``.
"""

import math
from abc import ABC, abstractmethod

from ptsf_drake.errors import ConfigurationError


def _positive_finite(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ConfigurationError(f"{name}={value!r} must be a number") from None
    if not math.isfinite(x) or x <= 0:
        raise ConfigurationError(f"{name}={value!r} must be finite and > 0")
    return x


class GainSchedule(ABC):
    """k1(t), k0(t) of the row ``hddot + k1 hdot + k0 h >= 0``."""

    @abstractmethod
    def gains(self, t: float) -> tuple[float, float]:
        """Returns (k1, k0) at time t (any t >= 0)."""

    @abstractmethod
    def rate(self, t: float) -> float:
        """The first-order gain r(t) with ``y2 = hdot + r h`` (eq. 12).

        The row must factor as ``d/dt y2 + s(t) y2 >= 0`` with ``s`` bounded
        on [0, T), so that ``y2(0) > 0`` (condition (13), checked by the
        filter at its first tick) keeps ``y2 > 0`` and then ``h > 0``.
        """

    def first_order_gain(self, t: float) -> float:
        """alpha(t) of the relative-degree-1 row ``hdot + alpha h >= 0``."""
        raise ConfigurationError(
            f"{self!r} has no relative-degree-1 gain (first_order_gain)"
        )

    def first_order_integral(self, t: float) -> float:
        """``int_0^t alpha(s) ds`` (closed form)."""
        raise ConfigurationError(
            f"{self!r} has no relative-degree-1 gain (first_order_integral)"
        )

    @property
    def first_order_gain_max(self) -> float:
        """The largest alpha(t) over every t >= 0."""
        raise ConfigurationError(
            f"{self!r} has no relative-degree-1 gain (first_order_gain_max)"
        )

    def first_order_bound(self, t: float, h0: float) -> float:
        """``h0 exp(-int_0^t alpha)``: h(t) when ``hdot + alpha h = 0``, and a
        lower bound of h(t) while ``hdot + alpha h >= 0`` holds (comparison
        lemma, as eq. 32)."""
        return h0 * math.exp(-self.first_order_integral(t))


class PrescribedTimeSchedule(GainSchedule):
    """The PTSf schedule: ``m = sat(mu2(t))``, ``k1 = 2 c m``, ``k0 = c m' + c^2 m^2``.

    Args:
        T: prescribed time in seconds (the task duration).
        c: the paper's design gain c > 0 (eq. 12).
        mu2_max: where mu2 is saturated (>= 1; the paper uses 6.25).
        blend: width, in units of mu2, of the C1 blend into the saturation;
            0 is the hard (but consistent) clip. The blend starts at
            ``mu2_max - blend/2`` and ends at ``mu2_max + blend/2``, so the
            saturated value is still ``mu2_max``.
    """

    def __init__(self, *, T: float, c: float, mu2_max: float, blend: float = 0.0):
        self.T = _positive_finite(T, "T")
        self.c = _positive_finite(c, "c")
        self.mu2_max = _positive_finite(mu2_max, "mu2_max")
        if self.mu2_max < 1.0:
            raise ConfigurationError(f"mu2_max={mu2_max!r} must be >= 1 (mu2(0) = 1)")
        try:
            self.blend = float(blend)
        except (TypeError, ValueError):
            raise ConfigurationError(f"blend={blend!r} must be a number") from None
        if not math.isfinite(self.blend) or not (
            0.0 <= self.blend <= 2.0 * (self.mu2_max - 1.0)
        ):
            raise ConfigurationError(
                f"blend={blend!r} must be in [0, 2 (mu2_max - 1)] = "
                f"[0, {2.0 * (self.mu2_max - 1.0):g}]"
            )
        self._x0 = self.mu2_max - 0.5 * self.blend  # blend starts (mu2 units)
        self._x1 = self.mu2_max + 0.5 * self.blend  # saturated from here on
        # Past t_sat the gain is constant; mu_k is never evaluated there.
        self.t_saturation = self.T * (1.0 - 1.0 / math.sqrt(self._x1))

    def m(self, t: float) -> tuple[float, float]:
        """The saturated gain m(t) and its time derivative dm/dt."""
        if t >= self.t_saturation:
            return self.mu2_max, 0.0
        mu1 = self.T / (self.T - t)  # eq. 9
        mu2 = mu1 * mu1
        dmu2 = (2.0 / self.T) * mu2 * mu1  # eq. 10: d/dt mu2 = (2/T) mu3
        if mu2 <= self._x0:
            return mu2, dmu2
        # Quadratic blend: sat(x) = x - (x - x0)^2 / (2 (x1 - x0)).
        w = self._x1 - self._x0
        return mu2 - (mu2 - self._x0) ** 2 / (2.0 * w), (
            1.0 - (mu2 - self._x0) / w
        ) * dmu2

    def gains(self, t):
        m, dm = self.m(t)
        return 2.0 * self.c * m, self.c * dm + (self.c * m) ** 2

    def rate(self, t):
        return self.c * self.m(t)[0]

    def first_order_gain(self, t):
        """``alpha = c m(t)`` (eq. 12's first stage; ``c mu2_max`` past the
        saturation, at and after T too)."""
        return self.c * self.m(t)[0]

    @property
    def first_order_gain_max(self):
        return self.c * self.mu2_max

    def first_order_integral(self, t):
        """``c int_0^t m``: ``c T (mu1(t) - 1)`` before the blend (eq. 32's
        integral), then the blend's and the saturation's closed forms."""
        T, x0, x1 = self.T, self._x0, self._x1
        t = max(float(t), 0.0)
        t0 = T * (1.0 - 1.0 / math.sqrt(x0))  # the blend starts (mu2 = x0)
        t1 = self.t_saturation
        if t <= t0:
            return self.c * T * (T / (T - t) - 1.0)
        total = T * (math.sqrt(x0) - 1.0)  # int_0^t0 mu2 = T (mu1(t0) - 1)
        if x1 > x0:
            # m = mu2 - (mu2 - x0)^2 / (2 w) on [t0, min(t, t1)], with
            # int mu2 = T mu1 and int (mu2 - x0)^2 = T mu3 / 3 - 2 x0 T mu1 + x0^2 s
            # (eq. 10: d/ds mu_k = (k / T) mu_{k+1}).
            def F(s):
                mu1 = T / (T - s)
                quad = T * mu1**3 / 3.0 - 2.0 * x0 * T * mu1 + x0 * x0 * s
                return T * mu1 - quad / (2.0 * (x1 - x0))

            total += F(min(t, t1)) - F(t0)
        if t > t1:
            total += self.mu2_max * (t - t1)
        return self.c * total

    def __repr__(self):
        return (
            f"PrescribedTimeSchedule(T={self.T}, c={self.c}, "
            f"mu2_max={self.mu2_max}, blend={self.blend})"
        )


class ExponentialSchedule(GainSchedule):
    """The ESf schedule (eq. 58): ``k1 = 3 rho``, ``k0 = 2 rho^2``.

    The characteristic polynomial is ``(s + rho)(s + 2 rho)``. Of its two
    factorisations the filter's start condition uses ``y2 = hdot + 2 rho h``
    (``rate = 2 rho``), with ``d/dt y2 + rho y2 >= 0``: ``y2(0) > 0``, that
    is ``hdot(0) + 2 rho h(0) > 0``, suffices for ``h > 0``, and it is
    necessary for the row held as an equality. (The PTSf-style ``hdot + rho
    h`` would refuse the safe starts with ``-2 rho < hdot/h <= -rho``.)
    """

    def __init__(self, *, rho: float):
        self.rho = _positive_finite(rho, "rho")

    def gains(self, t):
        return 3.0 * self.rho, 2.0 * self.rho**2

    def rate(self, t):
        return 2.0 * self.rho

    def first_order_gain(self, t):
        """``alpha = rho``: the ESf's row ``hdot + rho h >= 0``."""
        return self.rho

    @property
    def first_order_gain_max(self):
        return self.rho

    def first_order_integral(self, t):
        return self.rho * max(float(t), 0.0)

    def __repr__(self):
        return f"ExponentialSchedule(rho={self.rho})"
