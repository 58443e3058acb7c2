"""The engine's status codes, its diagnostics vector and its tick timing.

Both levels report one ``qp_status`` per tick:

- ``QP_SOLVED`` (0): the QP (or the nominal command, when it met every row);
- ``QP_FAILED_FEASIBLE_FALLBACK`` (1): the QP failed and the level's
  fallback (eq. 29's feasible point, or the stop ``v = 0``) meets every row;
- ``QP_FAILED_UNCERTIFIED_FALLBACK`` (2): the fallback, but some row is not
  met (no guarantee for this tick);
- ``QP_RELAXED`` (3): the least-violation relaxation (``relaxation.py``);
  ``max_violation`` says by how much;
- ``QP_SOLVED_MEASURED_VIOLATION`` (4, velocity level): the QP solved, but
  some row's h is < 0 at the measured state (``h_measured``,
  ``measured_violation``): the arm is already in a row's unsafe set.
"""

import math
import time
from array import array
from collections.abc import Sequence

import numpy as np

QP_SOLVED = 0
QP_FAILED_FEASIBLE_FALLBACK = 1
QP_FAILED_UNCERTIFIED_FALLBACK = 2
QP_RELAXED = 3
QP_SOLVED_MEASURED_VIOLATION = 4

UNREACHABLE_ROW = 1e-9
"""``||b_i||`` below this: no command changes the row."""

PHASES = ("robot_terms", "barrier_rows", "qp_update", "qp_solve", "output")
"""The parts of a tick, which sum to it (:class:`TickTimer`)."""

COMMON = (
    ("h", "m"),
    ("hdot", "m"),
    ("active", "m"),
    ("qp_status", 1),
    ("qp_failures", 1),
    ("max_violation", 1),
    ("rows_solved", 1),
    ("qp_rounds", 1),
)
"""The entries every level's diagnostics hold (each level orders its own)."""


def make_slices(entries: Sequence[tuple[str, int | str]], n: int, m: int):
    """Where each entry of ``entries`` (name, size: a number, ``"n"`` joints
    or ``"m"`` rows) sits in the vector; ``"_size"``: its length."""
    slices, start = {}, 0
    for name, size in entries:
        k = {"m": m, "n": n}.get(size, size)
        slices[name] = slice(start, start + k)
        start += k
    slices["_size"] = start
    return slices


def violations(A: np.ndarray, a: np.ndarray, slack: np.ndarray):
    """(max_i max(0, -slack_i) / ||b_i|| over the rows with b_i != 0, the
    number of violated rows with b_i = 0) of a tick's command."""
    if not slack.size or not math.isfinite(slack.sum()):
        return (math.nan if slack.size else 0.0), 0.0
    norms = np.sqrt(np.einsum("ij,ij->i", A, A))
    reachable = norms > UNREACHABLE_ROW
    violation = np.maximum(-slack, 0.0)
    worst = violation[reachable] / norms[reachable]
    unreachable = ~reachable & (violation > 1e-9 * (1.0 + np.abs(a)))
    return (float(worst.max()) if worst.size else 0.0), float(unreachable.sum())


class TickTimer:
    """With ``record_timing``, the wall time of every tick and of its
    :data:`PHASES` (48 bytes a tick); without, nothing."""

    __slots__ = ("phases", "seconds")

    def __init__(self, record_timing: bool):
        self.seconds = array("d") if record_timing else None
        self.phases = array("d") if record_timing else None

    def Record(self, start, t_terms, t_rows, t_qp, solve_s, mass_s) -> None:
        """The tick's seconds and its phases from its clock readings and the
        seconds of the solver and of M (which counts as a robot term)."""
        if self.seconds is None:
            return
        end = time.perf_counter()
        self.seconds.append(end - start)
        self.phases.extend(
            (
                t_terms - start + mass_s,
                t_rows - t_terms,
                t_qp - t_rows - solve_s - mass_s,
                solve_s,
                end - t_qp,
            )
        )

    def phases_by_name(self) -> dict[str, np.ndarray]:
        phases = np.array(self.phases).reshape(-1, len(PHASES))
        return {name: phases[:, i] for i, name in enumerate(PHASES)}
