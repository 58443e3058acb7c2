"""One filter engine for torque and velocity commands (``core.py``).

``FilterEngine`` runs the tick; a level (``levels.py``) says what differs:
``TorqueLevel`` (relative degree 2, nu, eqs. 22-29) or ``VelocityLevel``
(relative degree 1, v, eqs. 12/14 with the sampled-data margin). The
working-set QP is ``qp.py``, the least-violation relaxation
``relaxation.py``, the status codes and the timing ``diagnostics.py``.
"""

from ptsf_drake.engine.core import EngineResult, FilterEngine, TickResult, Workspace
from ptsf_drake.engine.diagnostics import (
    PHASES,
    QP_FAILED_FEASIBLE_FALLBACK,
    QP_FAILED_UNCERTIFIED_FALLBACK,
    QP_RELAXED,
    QP_SOLVED,
    QP_SOLVED_MEASURED_VIOLATION,
)
from ptsf_drake.engine.levels import TorqueLevel, VelocityLevel

__all__ = [
    "PHASES",
    "QP_FAILED_FEASIBLE_FALLBACK",
    "QP_FAILED_UNCERTIFIED_FALLBACK",
    "QP_RELAXED",
    "QP_SOLVED",
    "QP_SOLVED_MEASURED_VIOLATION",
    "EngineResult",
    "FilterEngine",
    "TickResult",
    "TorqueLevel",
    "VelocityLevel",
    "Workspace",
]
