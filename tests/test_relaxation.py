"""The least-violation relaxation (ptsf_drake/engine/relaxation.py): one
function, over the velocity level's bounding box and the torque level's
linear box ``lo <= G x <= hi``, on problems whose answer is known in closed
form."""

import numpy as np
import pytest
from pydrake.solvers import DaqpSolver

from ptsf_drake.engine.qp import WorkingSetQP
from ptsf_drake.engine.relaxation import Box, Relaxation, least_violation


def _relax(A, lb, x_nom, box, x_fallback, in_box=True):
    A = np.asarray(A, dtype=float)
    lb = np.asarray(lb, dtype=float)
    m, n = A.shape
    work = Relaxation(WorkingSetQP(n, m, DaqpSolver()), box is not None)
    slack = A @ np.asarray(x_fallback, dtype=float) - lb
    return least_violation(
        work, A, lb, np.asarray(x_nom, dtype=float), box, slack, in_box
    )


def test_opposite_rows_meet_halfway_and_the_free_joint_goes_to_the_box():
    """x0 >= 1 and x0 <= -1 cannot both hold: the least violation is x0 = 0
    (t = 1 on each); x1, free in the rows, is x_nom's, clipped to the
    velocity level's box |x| <= 2."""
    A, lb = [[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0]
    box = Box(None, np.full(2, -2.0), np.full(2, 2.0))
    x = _relax(A, lb, [0.7, 3.0], box, x_fallback=[0.0, 0.0])
    np.testing.assert_allclose(x, [0.0, 2.0], atol=1e-7)
    # Without the box, x1 is x_nom's.
    x = _relax(A, lb, [0.7, 3.0], None, x_fallback=[0.0, 0.0])
    np.testing.assert_allclose(x, [0.0, 3.0], atol=1e-7)


def test_a_linear_box_limits_the_row_it_cannot_meet():
    """The torque level's box on G x: with G = diag(2, 1) and 2 x0 <= 1, the
    row x0 >= 1 is met as far as the box allows (x0 = 0.5), and x1 is x_nom's
    within -1 <= x1 <= 1."""
    G = np.diag([2.0, 1.0])
    box = Box(G, np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    x = _relax([[1.0, 0.0]], [1.0], [0.0, -4.0], box, x_fallback=[0.0, 0.0])
    np.testing.assert_allclose(x, [0.5, -1.0], atol=1e-6)
    assert box.contains(x, 1e-6)


def test_no_row_ends_more_violated_than_at_the_fallback():
    """x0 >= 1 once and x0 <= -1 twice: least squares alone gives x0 = -1/3
    (the first row violated by 4/3); the fallback x0 = 1 meets the first row,
    so the relaxation may not violate it: x0 = 1."""
    A, lb = [[1.0], [-1.0], [-1.0]], [1.0, 1.0, 1.0]
    x = _relax(A, lb, [0.0], None, x_fallback=[1.0])
    np.testing.assert_allclose(x, [1.0], atol=1e-7)
    # With a fallback outside the box, there are no caps: least squares.
    box = Box(None, np.array([-5.0]), np.array([0.5]))
    x = _relax(A, lb, [0.0], box, x_fallback=[1.0], in_box=False)
    np.testing.assert_allclose(x, [-1.0 / 3.0], atol=1e-6)


def test_violations_are_measured_in_the_rows_normalised_units():
    """Scaling a row does not change the answer: the violation is the
    distance to its half-space, not its slack."""
    A, lb = np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([1.0, 1.0])
    for scale in (1e-3, 1e3):
        x = _relax(A * [[scale], [1.0]], lb * [scale, 1.0], [0.3, 0.0], None, [0, 0])
        np.testing.assert_allclose(x, [0.0, 0.0], atol=1e-6)


def test_a_violated_row_no_command_changes_keeps_the_fallback():
    assert (
        _relax([[0.0, 0.0], [1.0, 0.0]], [1.0, 0.0], [0.0, 0.0], None, [0, 0]) is None
    )


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_the_box_contains_nothing_that_is_not_finite(bad):
    box = Box(None, np.full(2, -1.0), np.full(2, 1.0))
    assert not box.contains(np.array([0.0, bad]))
