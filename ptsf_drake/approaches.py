"""How close a logged run came to each obstacle: per obstacle, per control point.

``safety_summary(plant, barriers, log)`` takes the barriers given to a
filter and a log of the plant's state (a Drake ``VectorLog``, or ``t`` and
``q`` arrays) and returns, for every (obstacle, control point) pair of the
``PointBarrier`` rows, the least signed distance over the log
(``Barrier.distance``, metres; < 0: the point was inside) and when; the
closest pair per obstacle and per point; and the rows it cannot measure from
q alone (joint limits, self-collision, moving obstacles, SceneGraph
distances), by label.

  log = LogVectorOutput(plant.get_state_output_port(), builder, 1e-3)
  ...
  print(ptsf.safety_summary(plant, barriers, log.FindLog(context)))
"""

from dataclasses import dataclass, field

import numpy as np
from pydrake.multibody.plant import MultibodyPlant

from ptsf_drake.barriers.moving import MovingBarrier
from ptsf_drake.barriers.point import PointBarrier
from ptsf_drake.errors import ConfigurationError
from ptsf_drake.robot_terms import ControlPoint, RobotTerms


@dataclass(frozen=True)
class Approach:
    """The closest approach of one control point to one obstacle."""

    obstacle: str
    point: str
    distance_m: float
    """The least signed distance over the log (m; < 0: inside)."""
    t_s: float
    """The first time it was reached (s)."""


@dataclass
class SafetySummary:
    """The closest approaches of a run (:func:`safety_summary`)."""

    approaches: list[Approach]
    """One per (obstacle, control point) pair, in the barriers' order."""
    not_measured: list[str] = field(default_factory=list)
    """Labels of the rows that q alone does not measure."""

    def closest(self) -> Approach | None:
        """The closest approach of all (None: no point row)."""
        return min(self.approaches, key=lambda a: a.distance_m, default=None)

    def per_obstacle(self) -> dict[str, Approach]:
        """Each obstacle's closest approach, over every control point."""
        return _least_by(self.approaches, lambda a: a.obstacle)

    def per_point(self) -> dict[str, Approach]:
        """Each control point's closest approach, over every obstacle."""
        return _least_by(self.approaches, lambda a: a.point)

    def as_dict(self) -> dict:
        """JSON-ready: the pairs, and the closest per obstacle and per point."""

        def row(a):
            return dict(
                obstacle=a.obstacle, point=a.point, distance_m=a.distance_m, t_s=a.t_s
            )

        return dict(
            pairs=[row(a) for a in self.approaches],
            per_obstacle={k: row(a) for k, a in self.per_obstacle().items()},
            per_point={k: row(a) for k, a in self.per_point().items()},
            not_measured=list(self.not_measured),
        )

    def __str__(self) -> str:
        lines = ["obstacle        point                     closest (mm)   at (s)"]
        lines += [
            f"{a.obstacle:<15} {a.point:<25} {a.distance_m * 1e3:12.2f} {a.t_s:8.3f}"
            for a in self.approaches
        ]
        if self.not_measured:
            lines.append("not measured from q: " + ", ".join(self.not_measured))
        return "\n".join(lines)


def _least_by(approaches, key) -> dict[str, Approach]:
    out: dict[str, Approach] = {}
    for a in approaches:
        k = key(a)
        if k not in out or a.distance_m < out[k].distance_m:
            out[k] = a
    return out


def point_name(point: ControlPoint) -> str:
    """``frame``, or ``frame@[x, y, z]`` for a point off the frame's origin."""
    if not any(point.p_BQ_m):
        return point.frame
    return f"{point.frame}@[{', '.join(f'{x:g}' for x in point.p_BQ_m)}]"


def safety_summary(
    plant: MultibodyPlant,
    barriers,
    log=None,
    *,
    t=None,
    q=None,
) -> SafetySummary:
    """The closest approach of every control point to every obstacle.

    Args:
        plant: the plant the filter guards (finalized; its model, as the
            filter's).
        barriers: the filter's barriers (``PointBarrier`` rows are measured;
            the others are listed in ``not_measured``).
        log: a Drake ``VectorLog`` whose first ``plant.num_positions()`` rows
            are q (the plant's state output logged); or, instead,
        t: (N,) sample times (s) and
        q: (N, nq) positions.

    Raises:
        ConfigurationError: neither a log nor t and q, shapes that do not
            match the plant, or a control point's frame not in the plant.
    """
    t, q = _samples(plant, log, t, q)
    rows = [
        b
        for b in barriers
        if isinstance(b, PointBarrier) and not isinstance(b.barrier, MovingBarrier)
    ]
    not_measured = [_label(b) for b in barriers if not any(b is r for r in rows)]
    points = list(dict.fromkeys(b.point for b in rows))
    d = np.full((len(t), len(rows)), np.inf)
    if rows:
        terms = RobotTerms(plant, points)
        at = {p: i for i, p in enumerate(points)}
        zero_v = np.zeros(plant.num_velocities())
        for k, qk in enumerate(q):
            terms.Update(qk, zero_v, dynamics=False, bias_acceleration=False)
            for j, b in enumerate(rows):
                d[k, j] = b.barrier.distance(terms.P[at[b.point]])
    approaches = []
    for j, b in enumerate(rows):
        k = int(np.argmin(d[:, j]))
        approaches.append(
            Approach(
                obstacle=b.barrier.name or b.label,
                point=point_name(b.point),
                distance_m=float(d[k, j]),
                t_s=float(t[k]),
            )
        )
    return SafetySummary(approaches=approaches, not_measured=not_measured)


def _label(barrier) -> str:
    return getattr(barrier, "label", None) or type(barrier).__name__


def _samples(plant, log, t, q):
    nq = plant.num_positions()
    if log is not None:
        if t is not None or q is not None:
            raise ConfigurationError("pass a log or t and q, not both")
        t = np.asarray(log.sample_times(), dtype=float)
        data = np.asarray(log.data(), dtype=float)
        if data.shape[0] < nq:
            raise ConfigurationError(
                f"the log has {data.shape[0]} rows; the plant has {nq} positions "
                "(log the plant's state or positions)"
            )
        q = data[:nq].T
    elif t is None or q is None:
        raise ConfigurationError("pass a log (a VectorLog of the state) or t and q")
    t = np.asarray(t, dtype=float).reshape(-1)
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape != (t.size, nq):
        raise ConfigurationError(
            f"q has shape {q.shape}; it must be (len(t), nq) = ({t.size}, {nq})"
        )
    if t.size == 0:
        raise ConfigurationError("the log has no sample")
    return t, q
