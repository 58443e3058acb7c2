r"""The two levels of the engine: what differs between the torque and velocity filter.

A level supplies the decision variable x, turns the row blocks' ``(b_i, h_i,
hdot_i, drift_i)`` into ``A x >= lb``, its box, its fallback and its output
(``core.py`` runs the rest).

**TorqueLevel** (relative degree 2, x = nu). Row i (eqs. 22-24, 58)::

    b_i' nu >= a_i [+ eps ||b_i||],
    a_i = -v' J_i' H_i J_i v - dh_i/dp Jdot_i v - k1 hdot_i - k0 h_i,

``nu_nom = (M [+ h D])^-1 (B tau_nom - C v - G - F [+ dhat])`` (eq. 27),
``tau = tau_nom + B^-1 (M [+ h D]) (nu - nu_nom)`` (eq. 28), the torque
limits as the box ``lower <= tau <= upper`` on nu, and the fallback eq. 29,
``nu = -k1 v - J+ Jdot v``. The math and the options: ``safety_filter.py``.

**VelocityLevel** (relative degree 1, x = v, or ``W^(1/2) v`` with weights).
Row i (eqs. 12, 14; ``docs/velocity.md``), for a command held over dt::

    b_i' v >= -alpha h_i - e_i + mu_i,    mu_i = (dt / 2) lambda_i v_max^2,

``alpha`` the schedule's first-order gain, e_i = dh_i/dt, lambda_i the
row's curvature bound (one per row, given at construction) and v_max the
largest |v| of the tick's box: the velocity limits and ``|v - v_prev| <=
a_max dt``. The fallback is the stop v = 0 and the output v. The math and
the options: ``velocity_filter.py``.
"""

import math
import time

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from scipy.linalg import lapack

from ptsf_drake.engine.diagnostics import (
    QP_SOLVED,
    QP_SOLVED_MEASURED_VIOLATION,
    violations,
)
from ptsf_drake.engine.objective import TaskSpaceObjective
from ptsf_drake.engine.options import (
    check_damping_step,
    check_margin,
    check_per_joint,
    check_period,
    check_torque_limits,
    check_velocity_limits,
)
from ptsf_drake.engine.relaxation import Box
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import RobotTerms, joint_damping
from ptsf_drake.schedules import GainSchedule

_GAINS_BY_ROW = 8
"""Up to this many rows the gains and the margin are added row by row (fewer
numpy calls); beyond, in one vectorized pass."""


def solve_spd(M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """M^-1 b for the (symmetric positive definite) mass matrix M: LAPACK's
    Cholesky solve, or the LU solve if M is not numerically positive definite."""
    _, x, info = lapack.dposv(M, b)
    return x if info == 0 else np.linalg.solve(M, b)


def sigma_min(terms: RobotTerms) -> float:
    """The smallest singular value of the stacked control-point Jacobian
    (Assumption 1: J has full row rank), 0 when it has more rows than joints.

    LAPACK's singular values of J itself (``dgesdd``), not the eigenvalues of
    ``J J'``: their square root has an absolute error of about ``sqrt(eps)
    sigma_max`` near a rank loss, where J's own are accurate to a few ``eps
    sigma_max``.
    """
    n_points = len(terms.P)
    if not n_points:  # joint-limit rows only: no Jacobian
        return math.nan
    if 3 * n_points > terms.nv:
        return 0.0
    J = terms.J.reshape(3 * n_points, terms.nv)
    singular, info = lapack.dgesdd(J, compute_uv=0)[1::2]
    if info != 0:
        return float(np.linalg.svd(J, compute_uv=False)[-1])
    return float(singular[-1])


def _inside(x: np.ndarray, pairs) -> bool:
    """lo_j <= x_j <= hi_j for every j (a loop over floats: cheaper than
    numpy calls on 7 joints; False for NaN)."""
    for x_j, (lo_j, hi_j) in zip(x.tolist(), pairs, strict=True):
        if not lo_j <= x_j <= hi_j:
            return False
    return True


def _count_at_bounds(x: np.ndarray, pairs) -> float:
    """How many x_j are at a bound of ``pairs`` (already moved in by the
    active tolerance)."""
    return float(
        sum(
            x_j <= lo_j or x_j >= hi_j
            for x_j, (lo_j, hi_j) in zip(x.tolist(), pairs, strict=True)
        )
    )


def _at_bound_pairs(lo, hi, tol):
    return [
        (lo_j + tol * (1.0 + abs(lo_j)), hi_j - tol * (1.0 + abs(hi_j)))
        for lo_j, hi_j in zip(lo.tolist(), hi.tolist(), strict=True)
    ]


class TorqueLevel:
    """Relative degree 2: nu, eqs. 22-29 (module docstring)."""

    second_order = True
    DIAGNOSTICS = (
        ("h", "m"),
        ("hdot", "m"),
        ("active", "m"),
        ("qp_status", 1),
        ("qp_failures", 1),
        ("delta_tau_norm", 1),
        ("sigma_min_J", 1),
        ("nominal_torque", "n"),
        ("max_violation", 1),
        ("unreachable_rows", 1),
        ("torque_limits_active", 1),
        ("rows_solved", 1),
        ("qp_rounds", 1),
    )

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers,
        schedule: GainSchedule,
        active_tolerance: float,
        margin_rad_s2: float = 0.0,
        torque_limits=None,
        implicit_damping_step_s: float | None = None,
    ):
        self.n = n = plant.num_velocities()
        self._schedule = schedule
        self._tol = active_tolerance
        self._margin = check_margin(margin_rad_s2)
        self._tau_lo, self._tau_hi = check_torque_limits(
            torque_limits, plant.num_actuated_dofs()
        )
        self.boxed = self._tau_lo is not None
        if self.boxed:
            # Per actuator, as Python floats (the checks on a few actuators
            # cost less as a loop than as numpy calls).
            self._limit_pairs = list(
                zip(self._tau_lo.tolist(), self._tau_hi.tolist(), strict=True)
            )
            self._at_limit_pairs = _at_bound_pairs(
                self._tau_lo, self._tau_hi, active_tolerance
            )
        # h D of a discrete plant's implicit damping (safety_filter.py), or
        # None: then eqs. 27-28 use M itself.
        hD = check_damping_step(implicit_damping_step_s, plant) * joint_damping(plant)
        self._implicit_damping = np.diag(hD) if hD.any() else None
        B = plant.MakeActuationMatrix()
        self._identity = bool(np.array_equal(B, np.eye(n)))

    @property
    def margin_rad_s2(self) -> float:
        return self._margin

    @property
    def torque_limits(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(lower, upper)`` per actuator, or None."""
        if self._tau_lo is None:
            return None
        return self._tau_lo.copy(), self._tau_hi.copy()

    def Index(self, sl) -> None:
        self._at = {k: s.start for k, s in sl.items() if k != "_size"}

    def Allocate(self, ws, sl) -> None:
        ws.A_qp = ws.A
        ws.nominal_torque = ws.diag[sl["nominal_torque"]]
        ws.k1 = 0.0

    @staticmethod
    def State(q, v) -> np.ndarray:
        return np.concatenate([np.asarray(q, dtype=float), np.asarray(v, dtype=float)])

    # ---- the rows --------------------------------------------------------

    def UpdateTerms(self, ws, x, dynamics):
        return ws.terms.UpdateFromState(x, dynamics=dynamics)

    def FillRows(self, ws, rows, terms, t, x, previous) -> None:
        """Eqs. 22-24 (or 58): ``A[i] nu >= lb[i]`` of every row. Each block
        writes its ``b_i``, h_i, hdot_i and hddot_drift_i from the stacked
        kinematics; then the gains and the margin, in one pass."""
        n = self.n
        q, v = x[:n], x[n:]
        k1, k0 = self._schedule.gains(t)
        ws.k1 = k1
        A, h, hdot, drift = ws.A, ws.h, ws.hdot, ws.drift
        rows.fill(terms, q, v, A, h, hdot, drift)
        lb, threshold, tol, margin = ws.lb, ws.active_threshold, self._tol, self._margin
        if lb.size <= _GAINS_BY_ROW:  # fewer numpy calls: Python floats
            for i, (d_i, hdot_i, h_i) in enumerate(
                zip(drift.tolist(), hdot.tolist(), h.tolist(), strict=True)
            ):
                a = -d_i - (k1 * hdot_i + k0 * h_i)  # eq. 23 (PTSf) or eq. 58 (ESf)
                if margin:
                    b = A[i]
                    a_lb = a + margin * math.sqrt(b @ b)
                else:
                    a_lb = a
                lb[i] = a_lb
                threshold[i] = tol * (1.0 + abs(a))
            return
        a = -drift - (k1 * hdot + k0 * h)  # eq. 23 (PTSf) or eq. 58 (ESf)
        if margin:  # a_i + eps ||b_i||
            np.add(a, margin * np.sqrt(np.einsum("ij,ij->i", A, A)), out=lb)
        else:
            lb[:] = a
        np.multiply(tol, 1.0 + np.abs(a), out=threshold)

    def RowsAt(self, ws, rows, t, q, v, previous):
        """(A, a, h, hdot) at (t, q, v); ``a`` with the margin."""
        x = self.State(q, v)
        terms = ws.terms.Update(x[: self.n], x[self.n :], dynamics=False)
        self.FillRows(ws, rows, terms, t, x, previous)
        return ws.A.copy(), ws.lb.copy(), ws.h.copy(), ws.hdot.copy()

    # ---- the nominal, the box --------------------------------------------

    def _mass(self, terms):
        """M, or ``M + h D`` for a discrete plant's implicit damping: the map
        from acceleration to force of eqs. 27-28."""
        if self._implicit_damping is None:
            return terms.M
        return terms.M + self._implicit_damping

    def Nominal(self, ws, terms, tau_nom, nu_nom, dhat):
        """Eq. 27, ``nu_nom = M^-1 (B tau_nom - C v - G - F [+ dhat])``; or the
        given nu_nom, which a discrete plant realises as ``(M + h D)^-1 M
        nu_nom`` (the input's contract)."""
        if nu_nom is None:
            if callable(dhat):
                dhat = dhat()
            tau_gen = tau_nom if self._identity else terms.actuation @ tau_nom
            if dhat is None:
                return solve_spd(self._mass(terms), tau_gen - terms.bias)
            return solve_spd(self._mass(terms), tau_gen - terms.bias + dhat)
        if self._implicit_damping is None:
            return nu_nom
        if not terms.has_mass_matrix:
            terms.UpdateMassMatrix()
        return solve_spd(self._mass(terms), terms.M @ nu_nom)

    def _torque_map(self, terms):
        """``B^-1 M``: the torque of an acceleration change (eq. 28)."""
        if self._identity:
            return self._mass(terms)
        return terms.actuation_inverse @ self._mass(terms)

    def _within_limits(self, tau, tol=0.0) -> bool:
        """Is ``tau`` within the torque limits (each widened by ``tol (1 +
        |limit|)``)? True without limits."""
        lo, hi = self._tau_lo, self._tau_hi
        if lo is None:
            return True
        if tol:
            return bool(
                (tau >= lo - tol * (1.0 + np.abs(lo))).all()
                and (tau <= hi + tol * (1.0 + np.abs(hi))).all()
            )
        return _inside(tau, self._limit_pairs)

    def NominalInBox(self, ws, tau_nom) -> bool:
        return self._within_limits(tau_nom)

    def PrepareSolve(self, ws, terms) -> float:
        """Eq. 28 needs M: computed now if the tick did not; its seconds."""
        if terms.has_mass_matrix:
            return 0.0
        start = time.perf_counter()
        terms.UpdateMassMatrix()
        return time.perf_counter() - start

    def InBox(self, ws, terms, nu, tau_nom, nu_nom):
        """(within the limits, eq. 28's torque of nu)."""
        tau = tau_nom + self._torque_map(terms) @ (nu - nu_nom)  # eq. 28
        return self._within_limits(tau), tau

    def Box(self, ws, terms, tau_nom, nu_nom) -> Box:
        """``lower - tau_nom + G nu_nom <= G w <= upper - tau_nom + G nu_nom``,
        G = B^-1 M (eq. 28)."""
        G = self._torque_map(terms)
        c = G @ nu_nom - tau_nom
        return Box(G, self._tau_lo + c, self._tau_hi + c)

    # ---- the fallback and the output -------------------------------------

    def Fallback(self, ws, terms, x, tau_nom, nu_nom):
        """Eq. 29 with the stacked Jacobian, ``nu = -k1 v - J+ Jdot v``:
        (nu, slack, meets every row and limit, within the limits)."""
        if not terms.has_mass_matrix:  # eq. 28 needs M
            terms.UpdateMassMatrix()
        A, a, v = ws.A, ws.lb, x[self.n :]
        if len(terms.P):
            J = terms.J.reshape(-1, terms.nv)
            Jdot_v = terms.Jdot_v.reshape(-1)
            nu = -ws.k1 * v - np.linalg.pinv(J) @ Jdot_v
        else:  # joint-limit rows only: b' nu - a = k0 h >= 0 exactly
            nu = -ws.k1 * v
        slack = A @ nu - a
        within = self._tau_lo is None or self._within_limits(
            tau_nom + self._torque_map(terms) @ (nu - nu_nom), 1e-9
        )
        certified = within and bool(np.all(slack >= -1e-9 * (1.0 + np.abs(a))))
        return nu, slack, certified, within

    def Output(self, ws, terms, tau_nom, nu, nu_nom, tau, slack, status, failures):
        """Eq. 28, ``tau_safe = tau_nom + B^-1 M (nu - nu_nom)`` (``tau`` when
        the solve evaluated it within the limits), and the diagnostics."""
        diag, at = ws.diag, self._at
        if nu is nu_nom:
            ws.output[:] = tau_nom
            tau = tau_nom
            delta_norm = 0.0
        elif tau is not None:
            delta = tau - tau_nom
            ws.output[:] = tau
            delta_norm = math.sqrt(delta @ delta)
        else:
            delta = self._mass(terms) @ (nu - nu_nom)  # eq. 28
            if not self._identity:
                delta = terms.actuation_inverse @ delta
            tau = tau_nom + delta
            if self._tau_lo is not None and not self._within_limits(tau):
                # Clipped (it moves only by the solver's tolerance, unless
                # eq. 29 exceeded them): the rows' slack of the acceleration
                # the clipped torque commands (eq. 28 inverted).
                clipped = np.clip(tau, self._tau_lo, self._tau_hi)
                B_delta = clipped - tau_nom
                if not self._identity:
                    B_delta = terms.actuation @ B_delta
                nu_c = nu_nom + solve_spd(self._mass(terms), B_delta)
                tau, slack = clipped, ws.A @ nu_c - ws.lb
                delta = tau - tau_nom
            ws.output[:] = tau
            delta_norm = math.sqrt(delta @ delta)
        np.less_equal(slack, ws.active_threshold, out=ws.active)
        ws.nominal_torque[:] = tau_nom
        diag[at["qp_status"]] = status
        diag[at["qp_failures"]] = failures
        diag[at["delta_tau_norm"]] = delta_norm
        diag[at["sigma_min_J"]] = sigma_min(terms)
        if status != QP_SOLVED:
            diag[at["max_violation"]], diag[at["unreachable_rows"]] = violations(
                ws.A, ws.lb, slack
            )
        else:
            diag[at["max_violation"]] = diag[at["unreachable_rows"]] = 0.0
        if self._tau_lo is not None:
            diag[at["torque_limits_active"]] = _count_at_bounds(
                tau, self._at_limit_pairs
            )
        diag[at["rows_solved"]] = ws.rows_solved
        diag[at["qp_rounds"]] = ws.rounds
        return nu

    def Flag(self, ws, status) -> int:
        """The tick's status (the torque level reads the measured state)."""
        return status

    def Hold(self, ws, tau_nom, failures, previous) -> None:
        """No rows: tau_safe = tau_nom (clipped to the torque limits)."""
        diag, at = ws.diag, self._at
        diag[:] = 0.0
        ws.nominal_torque[:] = tau_nom
        tau = tau_nom
        if self._tau_lo is not None:
            tau = np.clip(tau_nom, self._tau_lo, self._tau_hi)
            diag[at["torque_limits_active"]] = _count_at_bounds(
                tau, self._at_limit_pairs
            )
        ws.output[:] = tau
        diag[at["qp_failures"]] = failures


class VelocityLevel:
    """Relative degree 1: v, eqs. 12/14 with the sampled-data margin (module
    docstring).

    Args (keywords, besides the engine's):
        period_s: dt, the period the command is held for.
        curvature_bounds: lambda_i >= 0 per row (units of h per rad^2); 0:
            no guarantee between samples for that row. None: all 0.
        velocity_limits: ``(lower, upper)`` per joint (lower <= 0 <= upper;
            default the plant's).
        acceleration_limit: optional a_max > 0 per joint.
        weights: optional W > 0 per joint.
        objective: optional :class:`~ptsf_drake.engine.objective.TaskSpaceObjective`:
            the cost ``|J_E (v - v_nom)|^2 + eps |v - v_nom|^2`` (x = L' v,
            ``L L'`` its metric at the tick's q); not with ``weights``.
    """

    second_order = False
    DIAGNOSTICS = (
        ("h", "m"),
        ("hdot", "m"),
        ("active", "m"),
        ("margin", "m"),
        ("qp_status", 1),
        ("qp_failures", 1),
        ("delta_v_norm", 1),
        ("nominal_velocity", "n"),
        ("velocity_limits_active", 1),
        ("rows_solved", 1),
        ("qp_rounds", 1),
        ("max_violation", 1),
        ("h_measured", "m"),
        ("measured_violation", 1),
        ("tracking_margin", "m"),
        ("tracking_error_ratio", 1),
    )
    boxed = True

    def __init__(
        self,
        *,
        plant: MultibodyPlant,
        barriers,
        schedule: GainSchedule,
        active_tolerance: float,
        period_s: float = 1e-3,
        curvature_bounds=None,
        velocity_limits=None,
        acceleration_limit=None,
        weights=None,
        objective=None,
        tracking_margins=None,
        tracking_error_rad=None,
        tracking_hessian=None,
    ):
        self.n = n = plant.num_velocities()
        m = len(barriers)
        self._schedule = schedule
        self._tol = active_tolerance
        self.period_s = check_period(period_s, schedule)
        lam = np.zeros(m) if curvature_bounds is None else curvature_bounds
        lam = np.array(lam, dtype=float).reshape(-1) if m else np.zeros(0)
        if lam.shape != (m,) or not np.all(np.isfinite(lam)) or np.any(lam < 0):
            raise ConfigurationError(
                f"curvature_bounds={curvature_bounds!r} must be {m} finite "
                "numbers >= 0 (one per row)"
            )
        self.curvature_bounds = lam
        self._lo, self._hi = check_velocity_limits(velocity_limits, plant, n)
        self._has_margin = bool(np.any(lam > 0))
        if self._has_margin and not (
            np.all(np.isfinite(self._lo)) and np.all(np.isfinite(self._hi))
        ):
            raise ConfigurationError(
                "curvature_bound > 0 (the velocity filter's default computes one "
                "per row) needs finite velocity limits (the margin uses v_max); "
                f"lower={self._lo.tolist()}, upper={self._hi.tolist()}: give "
                "velocity_limits=(lower, upper), or curvature_bound=0 (no "
                "guarantee between samples)"
            )
        self.acceleration_limit = check_per_joint(
            acceleration_limit, "acceleration_limit", n
        )
        w = check_per_joint(weights, "weights", n)
        self.weights = w
        self._sqrt_w = None if w is None else np.sqrt(w)
        self.objective = objective
        self._metric = None
        if objective is not None:
            if not isinstance(objective, TaskSpaceObjective):
                raise ConfigurationError(
                    f"objective={objective!r} must be None (|v - v_nom|^2, or "
                    "weighted) or a TaskSpaceObjective"
                )
            if w is not None:
                raise ConfigurationError(
                    f"weights={weights!r} and objective={objective!r}: give one "
                    "(the objective's metric replaces the diagonal weights)"
                )
            self._metric = objective.Bind(plant)
        self._static_box = self._BoxOf(self._lo, self._hi)
        self._SetTracking(m, tracking_margins, tracking_error_rad, tracking_hessian)

    def _SetTracking(self, m, tracking_margins, tracking_error_rad, terms) -> None:
        """delta_i (S3, units of h) of every row and e_bar (rad per joint),
        or 0 and None without a tracking bound; with ``terms`` (the rows'
        ``HessianTerms``, S7; NaN kappa: a row on the global delta_i), the
        local margin (S8-S11)."""
        n = self.n
        self.tracking_error_rad = None
        self.tracking_margins = np.zeros(m)
        self._local = None  # rows on the local margin (S8), or None
        if tracking_error_rad is None:
            if terms is not None:
                raise ConfigurationError(
                    "tracking_hessian is the local tracking margin's: give "
                    "tracking_error_rad too (or leave it None)"
                )
            return
        e_bar = np.broadcast_to(
            np.asarray(tracking_error_rad, dtype=float), (n,)
        ).copy()
        if not (np.all(np.isfinite(e_bar)) and np.all(e_bar > 0)):
            raise ConfigurationError(
                f"tracking_error_rad={tracking_error_rad!r} must be one finite "
                f"number > 0 or {n} of them (rad, |q_j - q_d,j| per joint)"
            )
        delta = np.asarray(tracking_margins, dtype=float).reshape(-1)
        if delta.shape != (m,) or not np.all(np.isfinite(delta)) or np.any(delta < 0):
            raise ConfigurationError(
                f"tracking_margins={tracking_margins!r} must be {m} finite "
                "numbers >= 0 (one per row)"
            )
        self.tracking_error_rad = e_bar
        self.tracking_margins = delta
        if terms is None:
            return
        if np.shape(terms.local) != (m,) or np.shape(terms.lengths) != (m, n):
            raise ConfigurationError(
                f"tracking_hessian has {np.shape(terms.local)} rows and lengths "
                f"{np.shape(terms.lengths)}: it must be {m} rows of {n} joints"
            )
        local = np.asarray(terms.local, bool)
        if not local.any():
            return
        self._local = local
        self._hessian = terms
        self._abs_e_bar = np.where(local[:, None], e_bar[None, :], 0.0)
        # S7: the points stay within rho of q_d's, for |q - q_d| <= e_bar and
        # over a tick at the velocity limits (a constant, so beta is one
        # function of q_d).
        v_lim = np.nan_to_num(np.maximum(np.abs(self._lo), np.abs(self._hi)))
        self._reach = terms.lengths @ (e_bar + v_lim * self.period_s)
        self._eDe = np.einsum("j,ijk,k->i", e_bar, terms.D, e_bar)  # e' D e
        self._eD = np.einsum("j,ijk->ik", e_bar, terms.D)  # e' D
        self._hLe = terms.hessian_p * (terms.lengths @ e_bar)  # |H_p| L . e
        # d|d|/ds <= L . |v| where G follows |d| (S10); none for a constant G
        self._moves = np.where(np.isnan(terms.gradient), self._eDe, 0.0)

    def LocalMargins(self, A, h):
        """(beta, G): beta_i(q_d) = |b_i(q_d)| . e_bar + G_i e_bar' D_i e_bar / 2
        (S8) from the rows' gradients A (m x n) and h at q_d, G_i their
        gradient bound near q_d (S7); inf on a row without one."""
        G = self._hessian.gradient_near(h, self._reach)
        beta = np.einsum("ij,ij->i", np.abs(A), self._abs_e_bar)
        beta += 0.5 * G * self._eDe
        return np.where(self._local, beta, math.inf), G

    def TrackingMargins(self, A, h) -> np.ndarray:
        """min(beta_i(q_d), delta_i) (S11) from the rows' A and h at q_d:
        h_i(q_d) above it keeps h_i >= 0 at the measured arm (delta_i alone
        without a local margin)."""
        if self._local is None:
            return self.tracking_margins
        return np.minimum(self.LocalMargins(A, h)[0], self.tracking_margins)

    @property
    def velocity_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._lo.copy(), self._hi.copy()

    def _BoxOf(self, lo, hi):
        """The tick's box: (lo, hi, their pairs, the pairs moved in by the
        active tolerance, v_max^2 of the margin, the box in the QP's x)."""
        s = self._sqrt_w
        v_max2 = float(np.sum(np.maximum(lo * lo, hi * hi))) if self._has_margin else 0
        return (
            lo,
            hi,
            list(zip(lo.tolist(), hi.tolist(), strict=True)),
            _at_bound_pairs(lo, hi, self._tol),
            v_max2,
            Box(None, lo, hi) if s is None else Box(None, s * lo, s * hi),
        )

    def TickBox(self, previous):
        """The velocity limits, and the acceleration bound around
        ``previous`` (the last command), as :meth:`_BoxOf`."""
        if self.acceleration_limit is None or previous is None:
            return self._static_box
        step = self.acceleration_limit * self.period_s
        return self._BoxOf(
            np.maximum(self._lo, previous - step), np.minimum(self._hi, previous + step)
        )

    def Index(self, sl) -> None:
        self._at = {k: s.start for k, s in sl.items() if k != "_size"}

    def Allocate(self, ws, sl) -> None:
        m = ws.lb.size
        plain = self._sqrt_w is None and self._metric is None
        ws.A_qp = ws.A if plain else np.zeros_like(ws.A, order="F")
        ws.A_metric = ws.A_qp  # the rows in x = L' v (Nominal points A_qp there)
        # The task metric is per workspace (its factor changes every tick).
        ws.metric = None if self._metric is None else self._metric.Copy()
        ws.zero = np.zeros(self.n)
        ws.e = np.zeros(m)  # dh/dt of each row
        ws.margin = ws.diag[sl["margin"]]
        ws.nominal = ws.diag[sl["nominal_velocity"]]
        ws.alpha = 0.0
        ws.box = self._static_box
        ws.h_measured = ws.diag[sl["h_measured"]]
        ws.h_margin = ws.h  # h - delta (S3): ws.h itself without tracking
        ws.e_measured = np.zeros(m)
        ws.measured = False  # the tick's measured h computed (Measure)
        ws.tracking = ws.diag[sl["tracking_margin"]]
        ws.tracking[:] = self.tracking_margins
        ws.error_ratio = 0.0

    @staticmethod
    def State(q, v) -> np.ndarray:
        return np.asarray(q, dtype=float)

    # ---- the rows --------------------------------------------------------

    def UpdateTerms(self, ws, x, dynamics):
        # At v = 0: no Jdot v (0), which the rows' drift (unused) would read.
        return ws.terms.Update(
            x[: self.n], ws.zero, dynamics=False, bias_acceleration=False
        )

    def FillRows(self, ws, rows, terms, t, x, previous) -> None:
        """``A v >= lb`` (module docstring) of every row at q, and the tick's
        box."""
        box = ws.box = self.TickBox(previous)
        rows.fill(terms, x[: self.n], ws.zero, ws.A, ws.h, ws.e, ws.drift)
        alpha = ws.alpha = self._schedule.first_order_gain(t)
        lb = ws.lb
        np.multiply(ws.h, -alpha, out=lb)  # eqs. 12, 14 (the first stage)
        lb -= ws.e
        if self._local is not None:  # S9: h - beta(q_d) >= 0, beta's rate
            h, delta = ws.h, self.tracking_margins
            v_abs = np.maximum(np.abs(box[0]), np.abs(box[1]))
            beta, G = self.LocalMargins(ws.A, h)
            # S10: beta's rate over the tick, |v_j| <= v_abs_j (the box):
            # e' |d2h/dq2| |v| <= |H_p| (L . e)(L . |v|) + G e' D |v|, and G's
            # own, e' D e (L . |v|)
            Lv = self._hessian.lengths @ v_abs
            rate = (self._hLe + self._moves) * Lv + G * (self._eD @ v_abs)
            # S11: either form's h - margin >= 0 keeps the arm clear; take the
            # cheaper row among those >= 0, else the larger h - margin.
            use = np.where(
                (h >= beta) & (h >= delta),
                alpha * beta + rate < alpha * delta,
                beta < delta,
            )
            margin = np.where(use, beta, delta)
            ws.tracking[:] = margin
            ws.h_margin = h - margin
            lb += alpha * margin
            lb += np.where(use, rate, 0.0)
        elif self.tracking_error_rad is not None:  # S4: h - delta >= 0 at q_d
            ws.h_margin = ws.h - self.tracking_margins
            lb += alpha * self.tracking_margins
        if self._has_margin:  # mu_i = (dt / 2) lambda_i v_max^2
            np.multiply(
                0.5 * self.period_s * box[4], self.curvature_bounds, out=ws.margin
            )
            lb += ws.margin
        if self._sqrt_w is not None:  # x = W^(1/2) v
            np.divide(ws.A, self._sqrt_w, out=ws.A_qp)
        np.multiply(self._tol, 1.0 + np.abs(lb), out=ws.active_threshold)

    def RowsAt(self, ws, rows, t, q, v, previous):
        """(A, lb, h, e) at (t, q): the rows, h and e = dh/dt."""
        x = self.State(q, v)
        self.FillRows(ws, rows, self.UpdateTerms(ws, x, False), t, x, previous)
        return ws.A.copy(), ws.lb.copy(), ws.h.copy(), ws.e.copy()

    # ---- the nominal, the box --------------------------------------------

    def Nominal(self, ws, terms, v_nom, given, extra):
        ws.nominal[:] = v_nom
        if ws.metric is not None:
            # v_nom meeting every row and the box is the QP's solution in
            # either variable: then x = v this tick, and no metric.
            if _inside(v_nom, ws.box[2]) and (ws.A @ v_nom - ws.lb).min() >= 0.0:
                ws.A_qp = ws.A
                return v_nom
            ws.A_qp = ws.A_metric  # x = L' v, Q = L L' at q
            ws.metric.Update(terms.plant, terms.context)
            ws.metric.RowsToX(ws.A, ws.A_qp)
            return ws.metric.ToX(v_nom)
        return v_nom if self._sqrt_w is None else self._sqrt_w * v_nom

    def NominalInBox(self, ws, v_nom) -> bool:
        return _inside(v_nom, ws.box[2])

    def PrepareSolve(self, ws, terms) -> float:
        return 0.0

    def InBox(self, ws, terms, x, v_nom, x_nom):
        return _inside(self._V(ws, x), ws.box[2]), None

    def Box(self, ws, terms, v_nom, x_nom) -> Box:
        if ws.metric is not None:  # lo <= L^-T x <= hi
            return Box(ws.metric.BoxMap(), ws.box[0], ws.box[1])
        return ws.box[5]

    def _V(self, ws, x):
        """v of the QP's x."""
        if ws.metric is not None:
            return ws.metric.ToV(x)
        return x if self._sqrt_w is None else x / self._sqrt_w

    # ---- the fallback and the output -------------------------------------

    def Fallback(self, ws, terms, x, v_nom, x_nom):
        """The stop v = 0: h is unchanged over the period for every static
        obstacle, exactly; it meets every row when ``alpha h_i + e_i >= 0``
        (the row without its margin). (0, slack, that, 0 in the box)."""
        exact = ws.alpha * ws.h_margin + ws.e
        certified = bool(np.all(exact >= -1e-12 * (1.0 + np.abs(ws.lb))))
        lo, hi = ws.box[0], ws.box[1]
        in_box = bool(np.all(lo <= 0.0) and np.all(hi >= 0.0))
        return ws.zero, -ws.lb, certified, in_box

    def Output(self, ws, terms, v_nom, x, x_nom, out, slack, status, failures):
        """v, and the diagnostics."""
        diag, at = ws.diag, self._at
        v = v_nom if x is x_nom else self._V(ws, x)
        ws.output[:] = v
        np.less_equal(slack, ws.active_threshold, out=ws.active)
        np.add(slack, ws.lb, out=ws.hdot)
        ws.hdot += ws.e  # b' v + e
        diag[at["max_violation"]] = (
            violations(ws.A, ws.lb, slack)[0] if status != QP_SOLVED else 0.0
        )
        self._Common(ws, v, v_nom, status, failures)
        return ws.output

    def _Common(self, ws, v, v_nom, status, failures) -> None:
        diag, at = ws.diag, self._at
        diag[at["qp_status"]] = status
        diag[at["qp_failures"]] = failures
        d = v - v_nom
        diag[at["delta_v_norm"]] = math.sqrt(d @ d)
        diag[at["velocity_limits_active"]] = _count_at_bounds(v, ws.box[3])
        diag[at["rows_solved"]] = ws.rows_solved
        diag[at["qp_rounds"]] = ws.rounds

    # ---- the measured state ----------------------------------------------

    def Measure(self, ws, rows, t, q_measured, q_set) -> None:
        """h of every row at the measured q (``rows`` at v = 0, into
        ``h_measured``), and ``max_j |q_j - q_d,j| / e_bar_j``; before the
        tick's rows at q_d (which then overwrite A)."""
        n = self.n
        q = np.asarray(q_measured, dtype=float)[:n]
        if rows.positions_only:  # h alone: the points' positions, no Jacobians
            rows.values(ws.terms.UpdatePositions(q), q, ws.A, ws.h_measured)
        else:
            terms = ws.terms.Update(q, ws.zero, dynamics=False, bias_acceleration=False)
            rows.fill(terms, q, ws.zero, ws.A, ws.h_measured, ws.e_measured, ws.drift)
        ws.measured = True
        e_bar = self.tracking_error_rad
        if e_bar is not None:
            ws.error_ratio = float(np.max(np.abs(q - q_set[:n]) / e_bar))

    def Flag(self, ws, status) -> int:
        """``measured_violation`` (rows with h < 0 at the measured state) and
        the tick's status: ``QP_SOLVED_MEASURED_VIOLATION`` for a solved QP
        with a violated row there."""
        diag, at = ws.diag, self._at
        if not ws.measured:  # the rows' own q is the measured one
            ws.h_measured[:] = ws.h
        ws.measured = False
        h = ws.h_measured
        count = 0 if h.min() >= 0.0 else int(np.count_nonzero(~(h >= 0.0)))
        diag[at["measured_violation"]] = count
        diag[at["tracking_error_ratio"]] = ws.error_ratio
        if count and status == QP_SOLVED:
            status = QP_SOLVED_MEASURED_VIOLATION
            diag[at["qp_status"]] = status
        return status

    def Hold(self, ws, v_nom, failures, previous) -> None:
        """No rows: v_nom clipped to the tick's box."""
        box = ws.box = self.TickBox(previous)
        ws.nominal[:] = v_nom
        v = np.clip(v_nom, box[0], box[1])
        ws.output[:] = v
        ws.diag[self._at["max_violation"]] = 0.0
        ws.rows_solved = ws.rounds = 0
        self._Common(ws, v, v_nom, QP_SOLVED, failures)
