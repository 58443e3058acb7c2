"""Figures of merit of a run (the numbers of ``summary.json``).

The functions that need a model of the arm take a ``plant`` and default to
the study's, built once per process and shared: :func:`default_controller_plant`
(the model the run's controller and filter used) or ``model.baxter_plant`` (the
arm alone).
"""

import functools
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers import PlaneBarrier, SphereBarrier
from ptsf_drake.baxter.diagram import MakeControllerPlant
from ptsf_drake.baxter.model import EFFORT_LIMITS_NM, baxter_plant
from ptsf_drake.baxter.scenario import (
    Scenario,
    make_obstacles,
    moving_sphere_path,
    scenario_to_dict,
)
from ptsf_drake.baxter.simulation import SimulationLog
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.robot_terms import RobotTerms

ACTIVATION_THRESHOLD_NM = 0.05
"""A filter counts as active once ``||tau_safe - tau_nom||`` exceeds this."""


def index_at(log: SimulationLog, t: float) -> int:
    """The tick closest to time t (clamped to the run)."""
    return int(np.clip(np.rint(t / log.scenario.control_period_s), 0, log.t.size - 1))


def sphere_distances(log: SimulationLog) -> np.ndarray:
    """``||p_tool - c|| - R`` per tick and sphere, shape (ticks, spheres)."""
    spheres = log.scenario.spheres
    if not spheres:
        return np.full((log.t.size, 0), np.inf)
    return np.stack(
        [
            np.linalg.norm(log.p_tool - np.asarray(s.center_m), axis=1) - s.radius_m
            for s in spheres
        ],
        axis=1,
    )


def plane_gaps(log: SimulationLog) -> np.ndarray:
    """``n . p_tool - d`` per tick and plane (the table gap), shape (ticks, planes)."""
    planes = log.scenario.planes
    if not planes:
        return np.full((log.t.size, 0), np.inf)
    return np.stack(
        [
            log.p_tool @ (np.asarray(p.normal) / np.linalg.norm(p.normal)) - p.offset_m
            for p in planes
        ],
        axis=1,
    )


def moving_sphere_centers(log: SimulationLog) -> np.ndarray:
    """Each moving sphere's centre at each tick, shape (spheres, ticks, 3)."""
    sc = log.scenario
    out = np.empty((len(sc.moving_spheres), log.t.size, 3))
    for i, spec in enumerate(sc.moving_spheres):
        out[i] = moving_sphere_path(spec, sc.sim_duration_s).vector_values(log.t).T
    return out


def moving_sphere_distances(log: SimulationLog) -> np.ndarray:
    """``||p_tool(t) - c(t)|| - R`` per tick and moving sphere, shape (ticks,
    moving spheres): the centre where the filter saw it at the tick."""
    radii = np.array([m.radius_m for m in log.scenario.moving_spheres])
    centers = moving_sphere_centers(log)
    return (np.linalg.norm(log.p_tool[None] - centers, axis=2) - radii[:, None]).T


def obstacle_distance(log: SimulationLog) -> np.ndarray:
    """Distance of the tool to the nearest obstacle surface, per tick (Fig. 4).

    Every obstacle of the scenario counts (``scenario.OBSTACLE_KINDS``, by
    its barrier's exact ``distance``, and the moving spheres); inf without
    obstacles.
    """
    columns = [_distances(ob, log.p_tool) for ob in make_obstacles(log.scenario)]
    columns += list(moving_sphere_distances(log).T)
    if not columns:
        return np.full(log.t.size, np.inf)
    return np.min(columns, axis=0)


def _distances(obstacle, points: np.ndarray) -> np.ndarray:
    """``obstacle.distance`` at every point (the sphere and the plane in one
    array operation each)."""
    if type(obstacle) is SphereBarrier:
        return np.linalg.norm(points - obstacle.center_m, axis=1) - obstacle.radius_m
    if type(obstacle) is PlaneBarrier:
        return points @ obstacle.normal - obstacle.offset_m
    return np.array([obstacle.distance(p) for p in points])


def activation_time(log: SimulationLog, threshold_nm=ACTIVATION_THRESHOLD_NM):
    """First time ``||tau_safe - tau_nom||`` exceeds the threshold, or None."""
    above = np.flatnonzero(log.delta_tau_norm > threshold_nm)
    return float(log.t[above[0]]) if above.size else None


def _min_or_none(x: np.ndarray):
    return float(np.min(x)) if x.size else None


@dataclass
class ObstacleDistances:
    """The tool's distances per tick: to each sphere (ticks, spheres), to each
    plane (ticks, planes) and to the nearest obstacle surface (ticks,)."""

    spheres: np.ndarray
    planes: np.ndarray
    nearest: np.ndarray


def obstacle_distances(log: SimulationLog) -> ObstacleDistances:
    """:func:`sphere_distances`, :func:`plane_gaps` and
    :func:`obstacle_distance` against ``log.scenario``'s obstacles."""
    return ObstacleDistances(
        spheres=sphere_distances(log),
        planes=plane_gaps(log),
        nearest=obstacle_distance(log),
    )


def summarize(
    log: SimulationLog,
    *,
    jerk: bool = True,
    distances: ObstacleDistances | None = None,
) -> dict:
    """The run's figures of merit; errors and gaps are taken at t = T.

    With ``jerk=False`` the jerk figures (:func:`jerk_summary`, which needs
    the mass matrix at every tick) are None: sweeps do not record them.
    ``distances`` replaces :func:`obstacle_distances` of ``log`` (obstacles
    that moved during the run, e.g. by an interactive session's sliders).
    """
    sc = log.scenario
    k_T = index_at(log, sc.duration_s)
    distances = distances or obstacle_distances(log)
    gaps = distances.planes
    ticks = log.tick_durations_s
    margin = distances.nearest  # all obstacles, the whole run (inf: none)
    return {
        "filter": sc.filter,
        "min_sphere_distance_m": _min_or_none(distances.spheres),
        "min_table_gap_m": _min_or_none(gaps),
        "final_table_gap_m": _min_or_none(gaps[k_T]),
        "final_tool_error_m": float(
            np.linalg.norm(log.p_tool[k_T] - log.p_tool_desired[k_T])
        ),
        "final_joint_error_deg": np.degrees(log.q[k_T] - log.q_desired[k_T]).tolist(),
        "activation_time_s": activation_time(log),
        "max_abs_torque_nm": np.abs(log.tau_safe).max(axis=0).tolist(),
        "safety_margin_m": float(margin.min()) if np.isfinite(margin).all() else None,
        "qp_failures": int(log.qp_failures),
        "qp_uncertified_fallbacks": int(np.sum(log.qp_status == 2)),
        "min_sigma_min_J": _min_or_none(log.sigma_min_J),
        "wall_time_s": float(log.wall_time_s),
        "filter_tick_median_us": float(np.median(ticks) * 1e6) if ticks.size else None,
        "filter_tick_p99_us": (
            float(np.percentile(ticks, 99) * 1e6) if ticks.size else None
        ),
        "time_at_T_s": float(log.t[k_T]),
        **(jerk_summary(log) if jerk else dict.fromkeys(JERK_KEYS)),
        "min_moving_sphere_distance_m": _min_or_none(moving_sphere_distances(log)),
        **real_arm_summary(log),
        "scenario": scenario_to_dict(sc),
    }


def torque_fuzziness(log: SimulationLog) -> np.ndarray:
    """How "fuzzy" each joint's commanded torque is (N m): a robust standard
    deviation of its second difference, ``1.4826 median_k |tau[k+1] - 2
    tau[k] + tau[k-1]| / sqrt(6)``.

    For a torque that is a smooth signal plus white noise of std sigma this
    is sigma: the second difference removes the smooth part (it changes it by
    ``h^2 d2tau/dt2``, 1e-5 N m for 10 N m/s^2 at 1 ms) and multiplies the
    noise's variance by 6; the median ignores the few ticks where a filter
    switches on sharply (docs/robustness.md, the experiment's claims).
    """
    if log.tau_safe.shape[0] < 3:
        return np.zeros(log.tau_safe.shape[1])
    second = np.abs(np.diff(log.tau_safe, n=2, axis=0))
    return 1.4826 * np.median(second, axis=0) / np.sqrt(6.0)


def real_arm_summary(log: SimulationLog) -> dict:
    """The figures of the robustness options (docs/robustness.md).

    ``qp_relaxed_ticks``: ticks with ``qp_status`` 3 (the least-violation
    relaxation); ``max_violation_rad_s2``: the largest ``max_violation`` of the
    filter (0: every row held); ``unreachable_row_ticks``: ticks with a
    violated row no acceleration could change; ``torque_limit_ticks``: ticks
    at which the filter's torque limits bind on some actuator;
    ``max_torque_over_limit_nm``: how far the commanded torque went beyond
    the actuators' 50/15 N m (0: never); ``torque_fuzziness_nm``: per joint,
    :func:`torque_fuzziness`.
    """
    over = np.maximum(np.abs(log.tau_safe) - EFFORT_LIMITS_NM, 0.0)
    violation = log.max_violation
    return {
        "qp_relaxed_ticks": int(np.sum(log.qp_status == 3)),
        "max_violation_rad_s2": float(np.nanmax(violation)) if violation.size else 0.0,
        "unreachable_row_ticks": int(np.sum(log.unreachable_rows > 0)),
        "torque_limit_ticks": int(np.sum(log.torque_limits_active > 0)),
        "max_torque_over_limit_nm": float(over.max()) if over.size else 0.0,
        "torque_fuzziness_nm": torque_fuzziness(log).tolist(),
    }


# ---- the models of the arm ---------------------------------------------------


@functools.lru_cache(maxsize=8)
def _controller_plant(damping_scale: float, payload_kg: float) -> MultibodyPlant:
    return MakeControllerPlant(damping_scale, payload_kg)


def default_controller_plant(scenario: Scenario) -> MultibodyPlant:
    """The controller's model of ``scenario`` (``MakeControllerPlant`` with its
    ``controller_damping_scale`` and ``controller_payload_kg``; the plain arm
    for the paper's runs), built once per process for each pair of values.

    Shared: make contexts from it, never change it.
    """
    return _controller_plant(
        float(scenario.controller_damping_scale),
        float(scenario.controller_payload_kg),
    )


# ---- jerk (paper Fig. 9) -----------------------------------------------------


def commanded_acceleration(
    log: SimulationLog, plant: MultibodyPlant | None = None
) -> np.ndarray:
    """The filter's commanded joint acceleration nu_safe per tick, rad/s^2.

    Inverts eq. 28 on the controller-side model:
    ``nu_safe[k] = M(q_k)^-1 (B tau_safe[k] - C v - G - F)`` at ``(q_k, v_k)``,
    which is exactly the QP's solution of tick k (the filter computes
    ``tau_safe = tau_nom + M (nu_safe - nu_nom)`` from the same terms).

    Args:
        plant: the controller's model (default: the one the run used,
            :func:`default_controller_plant` of ``log.scenario``; pass yours
            if the run was given its own ``controller_plant``).
    """
    if plant is None:
        plant = default_controller_plant(log.scenario)
    terms = RobotTerms(plant)
    nu = np.empty_like(log.q)
    for k in range(log.t.size):
        terms.Update(log.q[k], log.v[k], kinematics=False)
        nu[k] = np.linalg.solve(terms.M, terms.actuation @ log.tau_safe[k] - terms.bias)
    return nu


def joint_jerk(
    log: SimulationLog, nu: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Joint jerk, the commanded acceleration differenced at the control rate.

    ``jerk[k] = (nu_safe[k] - nu_safe[k-1]) / period`` at ``t[k]``, k >= 1,
    rad/s^3; returns ``(t[1:], jerk)``.

    How and why: the filter decides the joint acceleration ``nu_safe`` (the
    QP's solution, eq. 25) and the plant integrates it held over one period,
    so the arm's jerk is the rate of change of ``nu_safe``. It is recovered
    exactly from the logged torque (eq. 28 inverted,
    :func:`commanded_acceleration`) and differenced *once*: the error of a
    first difference is ``period/2 * d4q/dt4`` (well under 1 % here), and
    a jump of the jerk (a constraint switching on sharply, the ESf's
    signature) shows at the tick it happens. Differencing the logged q three
    times (or v twice) would divide the plant's step-to-step integration
    residue, and on hardware the sensor noise, by ``period^2`` or
    ``period^3``, and it adds the discrete plant's own effects (one period of
    delay, the implicit joint damping), which are not the filter's.
    """
    if nu is None:
        nu = commanded_acceleration(log)
    period = log.scenario.control_period_s
    return log.t[1:], np.diff(nu, axis=0) / period


def reference_jerk(log: SimulationLog) -> np.ndarray:
    """The reference's analytic joint jerk ``d3 q_d/dt3`` per tick, rad/s^3."""
    sc = log.scenario
    ref = ParabolicReference(
        q_start=sc.q_start,
        q_apex=sc.q_apex,
        q_goal=sc.q_goal,
        duration_s=sc.duration_s,
    )
    return np.array([ref.Evaluate(float(t))[3] for t in log.t])


def filter_active(log: SimulationLog, threshold_nm=ACTIVATION_THRESHOLD_NM):
    """Per tick: does the filter act, ``||tau_safe - tau_nom|| > threshold``?"""
    return log.delta_tau_norm > threshold_nm


def peak_jerk_in_window(
    log: SimulationLog,
    jerk: np.ndarray,
    *,
    start_s: float = 0.0,
    end_s: float | None = None,
    threshold_nm: float = ACTIVATION_THRESHOLD_NM,
) -> float | None:
    """``max_j max_k |jerk[k, j]|`` over the ticks k >= 1 with
    ``start_s <= t_k < end_s`` (default end: T/2) at which the filter acts;
    None if it never acts there. ``jerk`` is aligned as :func:`joint_jerk`'s.
    """
    if end_s is None:
        end_s = 0.5 * log.scenario.duration_s
    t = log.t[1:]
    mask = filter_active(log, threshold_nm)[1:] & (t >= start_s) & (t < end_s)
    return float(np.abs(jerk[mask]).max()) if mask.any() else None


JERK_KEYS = ("peak_early_jerk_rad_s3", "peak_active_jerk_rad_s3")
"""The keys :func:`jerk_summary` gives without a paired nominal run."""


def jerk_summary(
    log: SimulationLog,
    nu: np.ndarray | None = None,
    nominal_jerk: np.ndarray | None = None,
) -> dict:
    """Jerk figures of merit (rad/s^3), over the ticks where the filter acts.

    ``peak_early_jerk``: max over joints of |jerk| (:func:`joint_jerk`) while
    the filter acts before the apex turn, ``t < T/2`` (3 s: the paper's
    "beginning of the task", when the tool first meets the sphere; Fig. 9).
    ``peak_active_jerk``: the same over the whole run.

    With ``nominal_jerk``, the :func:`joint_jerk` of the nominal controller
    alone on the same scenario (a paired run, same ticks), also
    ``peak_early_filter_jerk``: the same maximum of ``|jerk - nominal_jerk|``,
    the jerk the filter adds. Before the filter first acts the two runs are
    identical, so this isolates the filter from the jerk of the reference and
    of the nominal loop (on this model the wrist joint 7 lags its reference
    by up to 2 deg without any filter, and its jerk near t = 3 s is larger
    than the PTSf's early effect on joints 1-6).

    All values are None when the filter never acts.
    """
    _, jerk = joint_jerk(log, nu)
    acts = filter_active(log).any()
    out = {
        "peak_early_jerk_rad_s3": peak_jerk_in_window(log, jerk) if acts else None,
        "peak_active_jerk_rad_s3": (
            peak_jerk_in_window(log, jerk, end_s=np.inf) if acts else None
        ),
    }
    if nominal_jerk is not None:
        if nominal_jerk.shape != jerk.shape:
            raise ValueError(
                f"nominal_jerk has shape {nominal_jerk.shape}; the run's jerk has "
                f"{jerk.shape}: the paired run must have the same ticks"
            )
        out["peak_early_filter_jerk_rad_s3"] = (
            peak_jerk_in_window(log, jerk - nominal_jerk) if acts else None
        )
    return out


def torque_beyond_gravity(
    log: SimulationLog, plant: MultibodyPlant | None = None
) -> np.ndarray:
    """``tau_safe - tau_g(q)`` per tick (N m): the torque Baxter's own gravity
    compensation does not supply (the paper's Fig. 8 limits exclude gravity).

    Args:
        plant: whose gravity is compensated (default: ``model.baxter_plant()``,
            the arm without a payload).
    """
    if plant is None:
        plant = baxter_plant()
    terms = RobotTerms(plant)
    out = np.empty_like(log.tau_safe)
    for k in range(log.t.size):
        terms.SetState(log.q[k], np.zeros_like(log.v[k]))
        g = -plant.CalcGravityGeneralizedForces(terms.context)
        out[k] = log.tau_safe[k] - terms.actuation_inverse @ g
    return out
