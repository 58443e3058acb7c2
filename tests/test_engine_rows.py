"""The engine's rows and QP against ``ptsf_drake.testing``'s reference, with
the obstacles in several orders.

A moving obstacle's row is its shape's at ``p - c`` with ``K = [J, Jdot v -
cddot, J v - cdot]``; the rows of the same control point listed after it
must still see the point's own kinematics. A drone falling at 1 m/s above
the table, listed first, in the middle and last: the engine's h, hdot and
commanded acceleration nu are the reference rows' (each row from its own
plant calls) and the QP on them (eqs. 25-26) solved by Drake's ``Solve``.
"""

import numpy as np
import pytest
from pydrake.solvers import MathematicalProgram, Solve

from ptsf_drake.barriers import (
    MovingSphereBarrier,
    PlaneBarrier,
    PointBarrier,
    SphereBarrier,
)
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.engine import QP_SOLVED, FilterEngine
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import reference_rows

SHAPES = {
    "drone": MovingSphereBarrier(radius_m=0.08, name="drone"),
    "table": PlaneBarrier(offset_m=-0.3, name="table"),
    "ball": SphereBarrier(center_m=[0.7, -0.4, 0.25], radius_m=0.1, name="ball"),
}


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _reference_nu(plant, barriers, schedule, t, q, v, tau_nom, motions):
    A, h, hdot, drift = reference_rows(plant, barriers, q, v, motions)
    k1, k0 = schedule.gains(t)
    a = -drift - k1 * hdot - k0 * h  # eq. 23
    terms = RobotTerms(plant).Update(q, v)
    nu_nom = np.linalg.solve(terms.M, tau_nom - terms.bias)  # eq. 27
    prog = MathematicalProgram()
    w = prog.NewContinuousVariables(len(q), "nu")
    prog.AddQuadraticCost(np.eye(len(q)), -nu_nom, w, is_convex=True)  # eq. 25
    prog.AddLinearConstraint(A, a, np.full(len(a), np.inf), w)  # eq. 26
    result = Solve(prog)
    assert result.is_success()
    return h, hdot, result.GetSolution(w), A, a


ORDERS = [
    ("drone", "table", "ball"),
    ("table", "drone", "ball"),
    ("ball", "table", "drone"),
]


@pytest.mark.parametrize("order", ORDERS, ids="-".join)
def test_the_rows_and_nu_are_the_references_in_any_order(plant, order):
    points = [ControlPoint(frame=TOOL_FRAME), ControlPoint(frame="right_wrist")]
    barriers = [
        PointBarrier(barrier=SHAPES[name], point=p) for name in order for p in points
    ]
    schedule = PrescribedTimeSchedule(T=3.0, c=2.0, mu2_max=1e3)
    engine = FilterEngine(plant=plant, barriers=barriers, schedule=schedule)
    rng = np.random.default_rng(11)
    lo, hi = plant.GetPositionLowerLimits() + 0.2, plant.GetPositionUpperLimits() - 0.2
    bound = 0
    for k in range(8):
        q, v = rng.uniform(lo, hi), rng.normal(scale=0.5, size=7)
        # The drone above the tool, falling at 1 m/s, decelerating.
        p_tool = plant.CalcPointsPositions(
            _context(plant, q),
            plant.GetFrameByName(TOOL_FRAME),
            np.zeros(3),
            plant.world_frame(),
        )[:, 0]
        above = p_tool + np.array([0.0, 0.0, 0.15])
        motion = np.r_[above, [0.0, 0.0, -1.0], [0.0, 0.0, 2.0]]
        tau_nom = RobotTerms(plant).Update(q, v).bias + rng.normal(scale=20, size=7)
        t = 0.1 * k
        got = engine.Solve(t, q, v, tau_nom, motions={"drone": motion})
        h, hdot, nu, A, a = _reference_nu(
            plant, barriers, schedule, t, q, v, tau_nom, {"drone_motion": motion}
        )
        np.testing.assert_allclose(got.h, h, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.hdot, hdot, rtol=1e-9, atol=1e-9)
        assert got.status == QP_SOLVED
        # Feasibility row by row on the reference rows, then the optimum.
        slack = A @ got.nu - a
        assert np.all(slack >= -1e-6 * (1.0 + np.abs(a))), slack
        scale = 1.0 + np.abs(nu).max()
        np.testing.assert_allclose(got.nu, nu, atol=1e-5 * scale)
        bound += bool(np.any(np.abs(slack) <= 1e-6 * (1.0 + np.abs(a))))
    assert bound >= 2  # rows bind: the rows shape nu, not only h


def _context(plant, q):
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    return context
