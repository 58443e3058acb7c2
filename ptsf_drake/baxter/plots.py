"""The paper's figures (Figs. 3-10) from simulation logs, with matplotlib.

Every function takes a list of :class:`Series` (one run each, with its label
and colour, so a method has the same colour in every figure) and returns a
``matplotlib.figure.Figure``; :func:`save_figure` writes it as PNG and a
vector format. Figures are made without pyplot and rendered by Agg when
saved: no display is needed, and importing this module does not change the
backend of an interactive session (a notebook shows the returned figures).

Figure numbers refer to the paper (Section V):

- Fig. 3 :func:`plot_tool_path` tool path in 3-D, the sphere and the table
- Fig. 4 :func:`plot_distance` distance to the nearest obstacle
- Fig. 5 :func:`plot_filter_torque` ``||tau_safe - tau_nom||``
  (:func:`plot_filter_velocity` ``||v_safe - v_nom||`` for a velocity run)
- Fig. 6 :func:`plot_joints` joint trajectories and the reference
- Fig. 7 :func:`plot_errors` tracking errors
- Fig. 8 :func:`plot_torques` joint torques with the effort limits
- Fig. 9 :func:`plot_jerk` joint jerks while the filter acts
- Fig. 10 :func:`plot_height_paths`, :func:`plot_height_outcomes`
"""

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from matplotlib.ticker import MaxNLocator

from ptsf_drake.baxter.metrics import (
    ACTIVATION_THRESHOLD_NM,
    filter_active,
    obstacle_distance,
)
from ptsf_drake.baxter.simulation import SimulationLog
from ptsf_drake.baxter.velocity_study import ACTIVATION_THRESHOLD_RAD_S, delta_v_norm

REFERENCE_STYLE = {
    "color": "black",
    "linestyle": "--",
    "linewidth": 1.0,
    "zorder": 5,
}
"""How the reference is drawn in every figure."""


@dataclass
class Series:
    """One run to draw: its log, legend label and colour.

    ``jerk_t`` and ``jerk`` (from :func:`ptsf_drake.baxter.metrics.joint_jerk`) are
    needed by :func:`plot_jerk` only.
    """

    label: str
    colour: str
    log: SimulationLog
    jerk_t: np.ndarray | None = None
    jerk: np.ndarray | None = None
    active: np.ndarray | None = None
    """Per ``jerk`` row, whether the filter acts (default: the torque study's
    :func:`~ptsf_drake.baxter.metrics.filter_active` at ``jerk_t``; a
    velocity run's is ``velocity_study.filter_acts``)."""


def _figure(width_in: float, height_in: float) -> Figure:
    return Figure(figsize=(width_in, height_in))


def _z(i: int, n: int) -> float:
    """Drawing order: the first series (the PTSf) on top of the others."""
    return 2.0 + 0.1 * (n - i)


def save_figure(
    fig: Figure,
    directory: Path,
    name: str,
    formats: Sequence[str] = ("png", "svg"),
    *,
    dpi: int = 90,
) -> list[Path]:
    """Writes ``directory/name.<format>`` for each format; returns the paths."""
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt in formats:
        path = directory / f"{name}.{fmt}"
        fig.savefig(path, dpi=dpi, bbox_inches="tight")
        paths.append(path)
    return paths


def _joint_grid(title: str, ylabel: str, n: int = 7):
    """A 4 x 2 grid: one panel per joint, the last cell for the legend."""
    fig = _figure(9.0, 9.0)
    axes = fig.subplots(4, 2, sharex=True)
    axes = axes.ravel()
    for j in range(n):
        axes[j].set_title(f"joint {j + 1}", fontsize=9, pad=2)
        axes[j].set_ylabel(ylabel, fontsize=8)
        axes[j].tick_params(labelsize=8)
        axes[j].grid(alpha=0.3)
    for ax in axes[n - 2 : n]:
        ax.set_xlabel("time (s)", fontsize=8)
        ax.tick_params(labelbottom=True)
    axes[-1].axis("off")
    fig.suptitle(title, fontsize=11)
    return fig, axes


def _legend_in_spare_cell(fig, axes, n: int = 7):
    handles, labels = axes[0].get_legend_handles_labels()
    axes[-1].legend(handles, labels, loc="center", fontsize=9, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 0.97))


def _mark_turn(ax, log: SimulationLog):
    """A faint vertical line at T/2, where the reference turns (the apex)."""
    ax.axvline(0.5 * log.scenario.duration_s, color="0.7", linewidth=0.8, zorder=0)


# ---- Fig. 3 ------------------------------------------------------------------


def _sphere_mesh(center, radius, n=18):
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2))
    return (
        center[0] + radius * np.cos(u) * np.sin(w),
        center[1] + radius * np.sin(u) * np.sin(w),
        center[2] + radius * np.cos(w),
    )


def _draw_obstacles_3d(ax, log: SimulationLog, extent):
    for s in log.scenario.spheres:
        ax.plot_wireframe(
            *_sphere_mesh(s.center_m, s.radius_m),
            color="0.55",
            linewidth=0.4,
            alpha=0.6,
        )
    (x0, x1), (y0, y1) = extent
    for p in log.scenario.planes:
        normal = np.asarray(p.normal, dtype=float) / np.linalg.norm(p.normal)
        if abs(normal[2]) < 0.9:
            continue  # only horizontal planes (tables) are drawn
        X, Y = np.meshgrid([x0, x1], [y0, y1])
        Z = (p.offset_m - normal[0] * X - normal[1] * Y) / normal[2]
        ax.plot_surface(X, Y, Z, color="tan", alpha=0.35, linewidth=0)


def _style_3d(ax, lo, hi):
    """Equal scale on the three axes, 4 ticks each, labels in metres."""
    for axis, a, b, name in zip(
        (ax.xaxis, ax.yaxis, ax.zaxis), lo, hi, "xyz", strict=True
    ):
        getattr(ax, f"set_{name}lim")(a, b)
        getattr(ax, f"set_{name}label")(f"{name} (m)")
        axis.set_major_locator(MaxNLocator(4))
    ax.tick_params(labelsize=8)
    ax.set_box_aspect(hi - lo)
    ax.view_init(elev=18, azim=-60)


def _extent(points: np.ndarray, log: SimulationLog):
    """(lo, hi): the box around ``points`` (N x 3) with a 5-cm margin, grown
    to hold the scenario's spheres."""
    lo, hi = points.min(axis=0) - 0.05, points.max(axis=0) + 0.05
    for s in log.scenario.spheres:
        c, r = np.asarray(s.center_m), s.radius_m
        lo, hi = np.minimum(lo, c - r), np.maximum(hi, c + r)
    return lo, hi


def _draw_side_view(side, log: SimulationLog) -> None:
    """The spheres' outlines and the horizontal tables on the y-z side view."""
    for s in log.scenario.spheres:
        side.add_patch(
            Circle(
                (s.center_m[1], s.center_m[2]),
                s.radius_m,
                facecolor="0.85",
                edgecolor="0.5",
                zorder=0,
            )
        )
    for p in log.scenario.planes:
        normal = np.asarray(p.normal, dtype=float) / np.linalg.norm(p.normal)
        if abs(normal[2]) >= 0.9 and abs(normal[1]) < 1e-9:
            side.axhline(p.offset_m / normal[2], color="tan", linewidth=3, zorder=0)
    side.set_aspect("equal")
    side.set_xlabel("y (m)")
    side.set_ylabel("z (m)")
    side.set_title("side view (y-z); grey: the sphere's outline", fontsize=9)
    side.grid(alpha=0.3)


def plot_tool_path(series: Sequence[Series], *, title: str | None = None) -> Figure:
    """Fig. 3: the tool path of each run, the reference, the sphere and table.

    Left: 3-D view. Right: side view onto the base frame's y-z plane, where
    the sphere's outline is a circle and the table a line.
    """
    log0 = series[0].log
    fig = _figure(11.0, 5.0)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    side = fig.add_subplot(1, 2, 2)
    pts = np.concatenate([s.log.p_tool for s in series] + [log0.p_tool_desired])
    lo, hi = _extent(pts, log0)
    _draw_obstacles_3d(ax, log0, ((lo[0], hi[0]), (lo[1], hi[1])))
    ax.plot(*log0.p_tool_desired.T, label="reference", **REFERENCE_STYLE)
    side.plot(log0.p_tool_desired[:, 1], log0.p_tool_desired[:, 2], **REFERENCE_STYLE)
    for i, s in enumerate(series):
        p = s.log.p_tool
        ax.plot(
            *p.T,
            color=s.colour,
            zorder=_z(i, len(series)),
            linewidth=1.6,
            label=s.label,
        )
        side.plot(
            p[:, 1], p[:, 2], color=s.colour, zorder=_z(i, len(series)), linewidth=1.6
        )
    start, goal = log0.p_tool_desired[0], log0.p_tool_desired[-1]
    for a, b, m, name in (
        (start, start, "o", "A (t = 0)"),
        (goal, goal, "s", "C (t = T)"),
    ):
        ax.scatter(*a, color="black", marker=m, s=25, label=name)
        side.scatter(b[1], b[2], color="black", marker=m, s=25)
    _style_3d(ax, lo, hi)
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    _draw_side_view(side, log0)
    fig.suptitle(title or "Tool path (Fig. 3)", fontsize=11)
    fig.tight_layout(rect=(0, 0.15, 1, 1))
    return fig


# ---- Figs. 4 and 5 -----------------------------------------------------------


def plot_distance(series: Sequence[Series]) -> Figure:
    """Fig. 4: distance of the tool to the nearest obstacle surface (mm).

    Right: the last half of the task, zoomed on the first 30 mm.
    """
    fig = _figure(11.0, 4.0)
    ax, zoom = fig.subplots(1, 2)
    for i, s in enumerate(series):
        d = obstacle_distance(s.log) * 1e3
        ax.plot(s.log.t, d, color=s.colour, zorder=_z(i, len(series)), label=s.label)
        zoom.plot(s.log.t, d, color=s.colour, zorder=_z(i, len(series)))
    T = series[0].log.scenario.duration_s
    for a in (ax, zoom):
        a.axhline(0.0, color="black", linewidth=0.8)
        a.set_xlabel("time (s)")
        a.set_ylabel("distance to nearest obstacle (mm)")
        a.grid(alpha=0.3)
        _mark_turn(a, series[0].log)
    zoom.set_xlim(0.5 * T, series[0].log.t[-1])
    zoom.set_ylim(-1.0, 30.0)
    zoom.set_title("zoom: t >= T/2, 0-30 mm", fontsize=9)
    ax.legend(fontsize=8)
    fig.suptitle("Distance to the nearest obstacle (Fig. 4)", fontsize=11)
    fig.tight_layout()
    return fig


def plot_filter_torque(series: Sequence[Series]) -> Figure:
    """Fig. 5: ``||tau_safe - tau_nom||`` (N m); dots mark activation."""
    fig = _figure(8.0, 4.0)
    ax = fig.subplots()
    for i, s in enumerate(series):
        ax.plot(
            s.log.t,
            s.log.delta_tau_norm,
            color=s.colour,
            zorder=_z(i, len(series)),
            label=s.label,
        )
        on = np.flatnonzero(filter_active(s.log))
        if on.size:
            ax.plot(
                s.log.t[on[0]],
                0.0,
                "o",
                color=s.colour,
                zorder=_z(i, len(series)),
                markersize=6,
            )
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"$\|\tau_{safe} - \tau_{nom}\|$ (N m)")
    ax.grid(alpha=0.3)
    _mark_turn(ax, series[0].log)
    ax.legend(
        fontsize=8,
        title=f"dots: first time above {ACTIVATION_THRESHOLD_NM} N m",
        title_fontsize=8,
    )
    ax.set_title("Torque added by the filter (Fig. 5)", fontsize=11)
    inset = ax.inset_axes((0.05, 0.45, 0.3, 0.45))
    for i, s in enumerate(series):
        inset.plot(
            s.log.t, s.log.delta_tau_norm, color=s.colour, zorder=_z(i, len(series))
        )
    inset.set_xlim(1.0, 0.45 * series[0].log.scenario.duration_s)
    inset.set_ylim(-0.1, 2.5)
    inset.set_title("onset", fontsize=8, pad=2)
    inset.tick_params(labelsize=7)
    inset.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def plot_filter_velocity(series: Sequence[Series]) -> Figure:
    """Fig. 5 of a velocity-commanded run: ``||v_safe - v_nom||`` (rad/s);
    dots mark activation (``velocity_study.ACTIVATION_THRESHOLD_RAD_S``)."""
    fig = _figure(8.0, 4.0)
    ax = fig.subplots()
    inset = ax.inset_axes((0.05, 0.45, 0.3, 0.45))
    peak = 0.0
    for i, s in enumerate(series):
        dv = delta_v_norm(s.log)
        z = _z(i, len(series))
        ax.plot(s.log.t, dv, color=s.colour, zorder=z, label=s.label)
        inset.plot(s.log.t, dv, color=s.colour, zorder=z)
        on = np.flatnonzero(dv > ACTIVATION_THRESHOLD_RAD_S)
        if on.size:
            ax.plot(s.log.t[on[0]], 0.0, "o", color=s.colour, zorder=z, markersize=6)
        onset = s.log.t < 0.45 * s.log.scenario.duration_s
        peak = max(peak, float(dv[onset].max(initial=0.0)))
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"$\|v_{safe} - v_{nom}\|$ (rad/s)")
    ax.grid(alpha=0.3)
    _mark_turn(ax, series[0].log)
    ax.legend(
        fontsize=8,
        title=f"dots: first time above {ACTIVATION_THRESHOLD_RAD_S} rad/s",
        title_fontsize=8,
    )
    ax.set_title("Velocity changed by the filter (Fig. 5)", fontsize=11)
    inset.set_xlim(1.0, 0.45 * series[0].log.scenario.duration_s)
    inset.set_ylim(-0.05 * peak - 1e-4, 1.1 * peak + 1e-4)
    inset.set_title("onset", fontsize=8, pad=2)
    inset.tick_params(labelsize=7)
    inset.grid(alpha=0.3)
    fig.tight_layout()
    return fig


# ---- Figs. 6-9: one panel per joint ------------------------------------------


def _plot_methods(ax, series: Sequence[Series], values) -> None:
    """One line per method on ``ax``: ``values(log)`` against time."""
    for i, s in enumerate(series):
        ax.plot(
            s.log.t,
            values(s.log),
            color=s.colour,
            zorder=_z(i, len(series)),
            label=s.label,
            linewidth=1.2,
        )


def plot_joints(series: Sequence[Series]) -> Figure:
    """Fig. 6: joint angles (deg) against the reference."""
    fig, axes = _joint_grid("Joint trajectories (Fig. 6)", "angle (deg)")
    log0 = series[0].log
    for j in range(log0.q.shape[1]):
        axes[j].plot(
            log0.t,
            np.degrees(log0.q_desired[:, j]),
            label="reference",
            **REFERENCE_STYLE,
        )
        _plot_methods(axes[j], series, lambda log, j=j: np.degrees(log.q[:, j]))
        _mark_turn(axes[j], log0)
    _legend_in_spare_cell(fig, axes)
    return fig


def plot_errors(series: Sequence[Series]) -> Figure:
    """Fig. 7: tracking errors ``q - q_d`` (deg)."""
    fig, axes = _joint_grid("Tracking errors q - q_d (Fig. 7)", "error (deg)")
    for j in range(series[0].log.q.shape[1]):
        _plot_methods(
            axes[j],
            series,
            lambda log, j=j: np.degrees(log.q[:, j] - log.q_desired[:, j]),
        )
        axes[j].axhline(0.0, color="black", linewidth=0.6)
        _mark_turn(axes[j], series[0].log)
    _legend_in_spare_cell(fig, axes)
    return fig


def plot_torques(series: Sequence[Series], limits_nm: Sequence[float]) -> Figure:
    """Fig. 8: the joint torques applied (``tau_safe``, N m) and +-limits."""
    fig, axes = _joint_grid(
        "Joint torques (Fig. 8); dotted: effort limits", "torque (N m)"
    )
    for j in range(series[0].log.q.shape[1]):
        _plot_methods(axes[j], series, lambda log, j=j: log.tau_safe[:, j])
        for sign in (-1, 1):
            axes[j].axhline(sign * limits_nm[j], color="0.3", linestyle=":")
        _mark_turn(axes[j], series[0].log)
    _legend_in_spare_cell(fig, axes)
    return fig


def plot_torque_detail(series: Sequence[Series]) -> Figure:
    """Fig. 8 zoomed: the same torques on each joint's own scale (no limits)."""
    fig, axes = _joint_grid("Joint torques, each on its own scale", "torque (N m)")
    for j in range(series[0].log.q.shape[1]):
        _plot_methods(axes[j], series, lambda log, j=j: log.tau_safe[:, j])
        _mark_turn(axes[j], series[0].log)
    _legend_in_spare_cell(fig, axes)
    return fig


def plot_jerk(series: Sequence[Series]) -> Figure:
    """Fig. 9: joint jerk (rad/s^3) at the ticks where the filter acts.

    The y axis is symmetric-logarithmic (linear within +-0.5 rad/s^3), so the
    early onset and the larger jerk of the turn are both visible.
    """
    fig, axes = _joint_grid(
        "Joint jerk while the filter acts (Fig. 9); symlog scale",
        r"jerk (rad/s$^3$)",
    )
    for s in series:
        if s.jerk is None:
            raise ValueError(f"series {s.label!r} has no jerk; compute it first")
    for j in range(series[0].log.q.shape[1]):
        for i, s in enumerate(series):
            on = filter_active(s.log)[1:] if s.active is None else s.active
            y = np.where(on, s.jerk[:, j], np.nan)
            axes[j].plot(
                s.jerk_t,
                y,
                color=s.colour,
                zorder=_z(i, len(series)),
                label=s.label,
                linewidth=1.0,
            )
        axes[j].set_yscale("symlog", linthresh=0.5, linscale=1.5)
        lo, hi = axes[j].get_ylim()
        ticks = [v for v in (-100, -10, -1, 0, 1, 10, 100) if lo <= v <= hi]
        axes[j].set_yticks(ticks, [f"{v:g}" for v in ticks])
        axes[j].minorticks_off()
        _mark_turn(axes[j], series[0].log)
    _legend_in_spare_cell(fig, axes)
    return fig


# ---- Fig. 10 -----------------------------------------------------------------


def plot_height_paths(cases: Sequence[tuple[str, Series]]) -> Figure:
    """Fig. 10 (a), (b): 3-D tool paths of a few sphere heights.

    Args:
        cases: (panel title, series) pairs; each series' own scenario gives
            its sphere.
    """
    fig = _figure(5.5 * len(cases), 5.0)
    for i, (title, s) in enumerate(cases):
        ax = fig.add_subplot(1, len(cases), i + 1, projection="3d")
        log = s.log
        lo, hi = _extent(np.concatenate([log.p_tool, log.p_tool_desired]), log)
        _draw_obstacles_3d(ax, log, ((lo[0], hi[0]), (lo[1], hi[1])))
        ax.plot(*log.p_tool_desired.T, label="reference", **REFERENCE_STYLE)
        ax.plot(*log.p_tool.T, color=s.colour, linewidth=1.6, label=s.label)
        ax.scatter(
            *log.p_tool_desired[-1], color="black", marker="s", s=25, label="goal C"
        )
        _style_3d(ax, lo, hi)
        ax.set_title(title, fontsize=9)
        ax.legend(loc="upper left", fontsize=8)
    fig.suptitle("The sphere lowered (Fig. 10)", fontsize=11)
    fig.tight_layout()
    return fig


OUTCOME_COLOURS = {"under": "#1f77b4", "over": "#ff7f0e", "stuck": "#d62728"}
"""Marker colour of each outcome of the height study."""


def plot_height_outcomes(
    rows: Sequence[dict],
    *,
    stuck_tolerance_m: float = 0.02,
    featured_dz_m: Sequence[float] = (),
) -> Figure:
    """Outcome of the height study against the sphere's shift.

    Top: the tool's height relative to the sphere centre where it passes the
    sphere (its sign is "over" or "under"). Bottom: the tool error at T
    (log scale; "stuck" runs miss the goal).

    Args:
        rows: dicts with ``sphere_dz_m``, ``outcome``, ``crossing_dz_m``,
            ``final_tool_error_m`` (see ``ptsf_drake.baxter.height_study``).
    """
    fig = _figure(8.0, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True)
    dz = np.array([r["sphere_dz_m"] for r in rows]) * 1e3
    _scatter_outcomes(top, bottom, rows, dz)
    top.axhline(0.0, color="black", linewidth=0.8)
    top.set_ylabel("tool height above the sphere\ncentre where it passes (mm)")
    top.legend(fontsize=8)
    bottom.axhline(
        stuck_tolerance_m * 1e3,
        color=OUTCOME_COLOURS["stuck"],
        linestyle="--",
        linewidth=1.0,
    )
    bottom.text(
        dz.min(),
        stuck_tolerance_m * 1e3 * 1.15,
        "above this: stuck (misses the goal)",
        fontsize=8,
        color=OUTCOME_COLOURS["stuck"],
    )
    bottom.set_yscale("log")
    bottom.set_ylim(0.05, 500.0)
    bottom.set_ylabel("tool error at T (mm)")
    _mark_featured(top, bottom, featured_dz_m)
    bottom.set_xlabel("sphere centre shift dz (mm)")
    for a in (top, bottom):
        a.grid(alpha=0.3)
    top.set_title("Obstacle-height study (Fig. 10)", fontsize=11)
    fig.tight_layout()
    return fig


def _scatter_outcomes(top, bottom, rows: Sequence[dict], dz: np.ndarray) -> None:
    """Each run's crossing height (top) and tool error at T (bottom) against
    its shift ``dz`` (mm), coloured by its outcome."""
    for outcome, colour in OUTCOME_COLOURS.items():
        sel = [i for i, r in enumerate(rows) if r["outcome"] == outcome]
        if not sel:
            continue
        top.scatter(
            dz[sel],
            [rows[i]["crossing_dz_m"] * 1e3 for i in sel],
            color=colour,
            label=f"passes {outcome}" if outcome != "stuck" else "stuck",
            zorder=3,
        )
        bottom.scatter(
            dz[sel],
            [max(rows[i]["final_tool_error_m"], 1e-6) * 1e3 for i in sel],
            color=colour,
            zorder=3,
        )


def _mark_featured(top, bottom, featured_dz_m: Sequence[float]) -> None:
    """A dotted line and a note at each of the paper's shifts."""
    for v in featured_dz_m:
        for a in (top, bottom):
            a.axvline(v * 1e3, color="0.6", linestyle=":", linewidth=1.0)
        bottom.annotate(
            f"paper: {v * 1e3:g} mm",
            (v * 1e3, 0.97),
            xycoords=("data", "axes fraction"),
            fontsize=7,
            ha="right",
            va="top",
            rotation=90,
            color="0.4",
        )
