"""The engine's torque (eq. 28) on the tick's own terms and within the limits.

- A nominal that meets every row but exceeds the torque limits is not passed
  through: the safe torque is the QP's with the limits' rows, the closest
  acceleration whose torque is within them.
- ``tau_safe - tau_nom = M(q) (nu - nu_nom)`` with M of the tick's q, tick
  after tick, also when nu_nom is given (the path that computes M only when
  the QP changes nu): the acceleration realized is the one that meets the
  rows.
"""

import numpy as np
import pytest
from pydrake.solvers import MathematicalProgram, Solve

from ptsf_drake.barriers import PlaneBarrier, PointBarrier, SphereBarrier
from ptsf_drake.baxter.model import TOOL_FRAME, MakeBaxterPlant
from ptsf_drake.engine import QP_SOLVED, FilterEngine
from ptsf_drake.robot_terms import ControlPoint, RobotTerms
from ptsf_drake.schedules import PrescribedTimeSchedule
from ptsf_drake.testing import reference_rows

EFFORT = np.full(7, 40.0)


@pytest.fixture(scope="module")
def plant():
    return MakeBaxterPlant()


def _barriers():
    points = [ControlPoint(frame=TOOL_FRAME), ControlPoint(frame="right_wrist")]
    shapes = [
        SphereBarrier(center_m=[0.7, -0.4, 0.25], radius_m=0.1, name="ball"),
        PlaneBarrier(offset_m=-0.3, name="table"),
    ]
    return [PointBarrier(barrier=s, point=p) for s in shapes for p in points]


def _schedule():
    return PrescribedTimeSchedule(T=3.0, c=2.0, mu2_max=1e3)


def test_a_nominal_meeting_every_row_beyond_the_limits_is_limited(plant):
    barriers = _barriers()
    engine = FilterEngine(
        plant=plant,
        barriers=barriers,
        schedule=_schedule(),
        torque_limits=(-EFFORT, EFFORT),
    )
    rng = np.random.default_rng(8)
    lo, hi = plant.GetPositionLowerLimits() + 0.2, plant.GetPositionUpperLimits() - 0.2
    checked = 0
    for _ in range(30):
        q, v = rng.uniform(lo, hi), rng.normal(scale=0.2, size=7)
        terms = RobotTerms(plant).Update(q, v)
        tau_nom = terms.bias + rng.normal(scale=60.0, size=7)  # beyond 40 N m
        A, h, hdot, drift = reference_rows(plant, barriers, q, v)
        k1, k0 = _schedule().gains(0.0)
        a = -drift - k1 * hdot - k0 * h
        nu_nom = np.linalg.solve(terms.M, tau_nom - terms.bias)
        if np.any(A @ nu_nom < a) or np.all(np.abs(tau_nom) <= EFFORT):
            continue  # only nominals that meet every row, beyond the limits
        checked += 1
        got = engine.Solve(0.0, q, v, tau_nom)
        assert got.status == QP_SOLVED
        assert np.all(np.abs(got.tau_safe) <= EFFORT * (1 + 1e-9))
        # The QP: closest nu to nu_nom meeting the rows and the limits.
        prog = MathematicalProgram()
        w = prog.NewContinuousVariables(7, "nu")
        prog.AddQuadraticCost(np.eye(7), -nu_nom, w, is_convex=True)
        prog.AddLinearConstraint(A, a, np.full(len(a), np.inf), w)
        M = terms.M
        prog.AddLinearConstraint(
            M, -EFFORT - tau_nom + M @ nu_nom, EFFORT - tau_nom + M @ nu_nom, w
        )
        result = Solve(prog)
        assert result.is_success()
        nu = result.GetSolution(w)
        np.testing.assert_allclose(got.nu, nu, atol=1e-5 * (1 + np.abs(nu).max()))
    assert checked >= 5


def test_eq28_uses_the_ticks_mass_matrix_tick_after_tick(plant):
    barriers = _barriers()
    engine = FilterEngine(plant=plant, barriers=barriers, schedule=_schedule())
    rng = np.random.default_rng(21)
    lo, hi = plant.GetPositionLowerLimits() + 0.2, plant.GetPositionUpperLimits() - 0.2
    changed = 0
    for k in range(20):
        q, v = rng.uniform(lo, hi), rng.normal(scale=0.5, size=7)
        terms = RobotTerms(plant).Update(q, v)
        tau_nom = terms.bias + rng.normal(scale=20.0, size=7)
        nu_nom = np.linalg.solve(terms.M, tau_nom - terms.bias)
        given = k % 2 == 0  # every other tick nu_nom given, as a run may
        got = engine.Solve(0.1 * k, q, v, tau_nom, nu_nom=nu_nom if given else None)
        dnu = got.nu - got.nu_nom
        changed += bool(np.abs(dnu).max() > 1e-6)
        np.testing.assert_allclose(
            got.tau_safe - tau_nom,
            terms.M @ dnu,
            atol=1e-9 * (1 + np.abs(terms.M @ dnu).max()),
        )
        # The acceleration this torque realizes meets every row.
        realized = np.linalg.solve(terms.M, got.tau_safe - terms.bias)
        A, h, hdot, drift = reference_rows(plant, barriers, q, v)
        k1, k0 = _schedule().gains(0.1 * k)
        a = -drift - k1 * hdot - k0 * h
        assert np.all(A @ realized - a >= -1e-6 * (1 + np.abs(a)))
    assert changed >= 6  # the QP moved nu on many ticks
