"""Figures of merit of a run (the numbers of ``summary.json``)."""

import numpy as np

from ptsf_drake.diagram import SimulationLog
from ptsf_drake.scenario import scenario_to_dict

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


def obstacle_distance(log: SimulationLog) -> np.ndarray:
    """Distance of the tool to the nearest obstacle surface, per tick (Fig. 4)."""
    both = np.concatenate([sphere_distances(log), plane_gaps(log)], axis=1)
    return both.min(axis=1) if both.size else np.full(log.t.size, np.inf)


def activation_time(log: SimulationLog, threshold_nm=ACTIVATION_THRESHOLD_NM):
    """First time ``||tau_safe - tau_nom||`` exceeds the threshold, or None."""
    above = np.flatnonzero(log.delta_tau_norm > threshold_nm)
    return float(log.t[above[0]]) if above.size else None


def _min_or_none(x: np.ndarray):
    return float(np.min(x)) if x.size else None


def summarize(log: SimulationLog) -> dict:
    """The run's figures of merit; errors and gaps are taken at t = T."""
    sc = log.scenario
    k_T = index_at(log, sc.duration_s)
    gaps = plane_gaps(log)
    ticks = log.tick_durations_s
    margin = obstacle_distance(log)  # all obstacles, the whole run (inf: none)
    return {
        "filter": sc.filter,
        "min_sphere_distance_m": _min_or_none(sphere_distances(log)),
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
        "scenario": scenario_to_dict(sc),
    }
