"""The study on a real arm: its target cases, the experiment preset, the claims.

What the robustness study (``python -m ptsf_drake.tools.robustness``,
docs/robustness.md) runs and how it judges a run, kept here so that the
tests, the notebook and the study share one definition:

- :data:`TARGET_CASES`: the cases of the real-arm targets (docs/robustness.md),
  each a set of scenario changes, run with ``robust: true``;
  :func:`target_checks` gives a run's verdicts against :data:`TARGETS`;
- :func:`robust_cost`: what ``--robust`` costs when nothing is wrong (gap at
  T and activation time against the paper's filter);
- :func:`experiment_changes`: the experiment-like preset (``--experiment``):
  unmodelled friction and velocity noise;
- :func:`conservatism_claim`, :func:`fuzziness_claim`: the two claims of the
  paper's Section V about its experiment, judged on runs of the preset.
"""

import math
from collections.abc import Mapping
from dataclasses import dataclass

EXPERIMENT_FRICTION_NM = 0.5
"""The preset's unmodelled Coulomb friction, on every joint (N m)."""
EXPERIMENT_NOISE_RAD_S = 0.02
"""The preset's velocity noise (rad/s, std per joint and tick)."""


def experiment_changes() -> dict:
    """The experiment-like preset as scenario changes: friction of
    :data:`EXPERIMENT_FRICTION_NM` on every joint of the simulated arm (no
    controller model has it; velocity scale ``friction_velocity_scale_rad_s``
    raised to each joint's discrete-plant floor) and velocity noise of
    :data:`EXPERIMENT_NOISE_RAD_S` on what the controller and the filter
    measure. The paper's filters, the paper's models otherwise."""
    return {
        "friction_nm": [EXPERIMENT_FRICTION_NM] * 7,
        "velocity_noise_std_rad_s": EXPERIMENT_NOISE_RAD_S,
    }


# ---- the targets --------------------------------------------------------------


@dataclass(frozen=True)
class Targets:
    """Issue 11's targets for ``--robust``, measured from ``summary.json``."""

    min_distance_m: float = -5e-4
    """Sphere and table: the closest approach must be at least this."""
    final_table_gap_m: float = 2e-3
    """The table gap at T must be at most this."""
    final_tool_error_m: float = 3e-3
    """The tool error at T must be at most this."""
    cost_gap_m: float = 5e-4
    """With nothing wrong: the gap at T within this of the paper filter's."""
    cost_activation_s: float = 0.1
    """With nothing wrong: the activation time within this of the paper's."""


TARGETS = Targets()

MIX = {
    "payload_kg": 0.3,
    "controller_damping_scale": 1.2,
    "friction_nm": [0.5] * 7,
    "velocity_noise_std_rad_s": 0.02,
}
"""The mixed case: payload, damping, friction and noise together."""

TARGET_CASES = {
    "exact model": {},
    "payload 0.3 kg": {"payload_kg": 0.3},
    "payload 0.5 kg": {"payload_kg": 0.5},
    "damping scale 0.8": {"controller_damping_scale": 0.8},
    "damping scale 1.2": {"controller_damping_scale": 1.2},
    "friction 0.5 N m + noise 0.02 rad/s": {
        "friction_nm": [0.5] * 7,
        "velocity_noise_std_rad_s": 0.02,
    },
    "mix, PTSf": dict(MIX),
    "mix, ESf rho = 4": {**MIX, "filter": "esf", "rho": 4.0},
}
"""Issue 11's cases (scenario changes; each run with ``robust: true``). The
mix is 0.3 kg unknown payload, damping scale 1.2, 0.5 N m friction and 0.02
rad/s noise."""

TORQUE_LIMIT_CASE = {
    "payload_kg": 1.5,
    "controller_payload_kg": 1.5,
    "torque_saturation": True,
    "torque_limits": True,
}
"""A known 1.5-kg payload, the plant's torques clamped at 50/15 N m, and the
filter knowing those limits (the torque-limit target)."""


def closest_approach_m(summary: Mapping) -> float:
    """The smaller of the tool's closest approach to the sphere and to the
    table (negative: penetration)."""
    values = [
        summary[k]
        for k in ("min_sphere_distance_m", "min_table_gap_m")
        if summary.get(k) is not None
    ]
    return min(values, default=math.inf)


def target_checks(summary: Mapping, targets: Targets = TARGETS) -> dict[str, bool]:
    """A run's verdicts: ``safe`` (closest approach), ``gap at T`` and ``tool
    error at T`` against ``targets``."""
    return {
        "safe": closest_approach_m(summary) >= targets.min_distance_m,
        "gap at T": summary["final_table_gap_m"] <= targets.final_table_gap_m,
        "tool error at T": summary["final_tool_error_m"] <= targets.final_tool_error_m,
    }


def robust_cost(paper: Mapping, robust: Mapping, targets: Targets = TARGETS) -> dict:
    """What ``--robust`` costs with an exact model: the differences of the gap
    at T (m) and of the activation time (s; None if a filter never acts),
    robust minus paper, and whether each is within ``targets``."""
    gap = robust["final_table_gap_m"] - paper["final_table_gap_m"]
    times = (robust["activation_time_s"], paper["activation_time_s"])
    act = None if None in times else times[0] - times[1]
    return {
        "gap_difference_m": gap,
        "activation_difference_s": act,
        "gap within target": abs(gap) <= targets.cost_gap_m,
        "activation within target": (
            times == (None, None)  # neither acts
            if act is None
            else abs(act) <= targets.cost_activation_s
        ),
    }


# ---- the paper's claims about its experiment (Section V) ----------------------


def conservatism_claim(simulation: Mapping, experiment: Mapping) -> dict:
    """ "With friction the low-gain ESf behaves more conservatively than in
    simulation": the ESf (rho = 1.5) run of the experiment preset against the
    same filter on the exact model.

    More conservative = it ends farther above the table at T and farther from
    the goal (the ESf with a low gain stops short of the boundary; friction
    resisting the motion makes it stop shorter). Returns both runs' gap and
    tool error at T and ``holds``: both larger with friction; also both runs'
    closest approach, which the verdict does not use (reported: on the way,
    friction may bring the tool closer).
    """
    out = {
        "gap_at_T_simulation_m": simulation["final_table_gap_m"],
        "gap_at_T_experiment_m": experiment["final_table_gap_m"],
        "tool_error_at_T_simulation_m": simulation["final_tool_error_m"],
        "tool_error_at_T_experiment_m": experiment["final_tool_error_m"],
        "closest_approach_simulation_m": closest_approach_m(simulation),
        "closest_approach_experiment_m": closest_approach_m(experiment),
    }
    out["holds"] = bool(
        experiment["final_table_gap_m"] > simulation["final_table_gap_m"]
        and experiment["final_tool_error_m"] > simulation["final_tool_error_m"]
    )
    return out


FUZZINESS_RATIO = 1.5
"""Torques count as "about equally fuzzy" when, on every joint, the fuzziest
method's torque fuzziness is at most this times the least fuzzy one's."""


def fuzziness_claim(
    runs: Mapping[str, Mapping], *, quiet: Mapping[str, Mapping] | None = None
) -> dict:
    """ "Noise makes the torques of all methods about equally fuzzy": the
    ``torque_fuzziness_nm`` (``metrics.torque_fuzziness``, per joint) of each
    method's run with noise.

    Returns, per joint, the ratio of the largest to the smallest fuzziness
    over the methods, and ``holds``: every ratio at most
    :data:`FUZZINESS_RATIO`. With ``quiet`` (the same methods without noise),
    also their fuzziness (``quiet_fuzziness_nm``) and each method's
    fuzziness with noise over without (``noise_factor``).
    """
    values = {name: run["torque_fuzziness_nm"] for name, run in runs.items()}
    joints = range(len(next(iter(values.values()))))
    ratios = []
    for j in joints:
        column = [values[name][j] for name in values]
        ratios.append(max(column) / min(column) if min(column) > 0 else math.inf)
    out = {
        "fuzziness_nm": values,
        "ratio_per_joint": ratios,
        "holds": bool(all(r <= FUZZINESS_RATIO for r in ratios)),
    }
    if quiet is not None:
        out["quiet_fuzziness_nm"] = {
            name: list(quiet[name]["torque_fuzziness_nm"]) for name in values
        }
        out["noise_factor"] = {
            name: [
                a / b if b > 0 else math.inf
                for a, b in zip(
                    values[name], quiet[name]["torque_fuzziness_nm"], strict=True
                )
            ]
            for name in values
        }
    return out
