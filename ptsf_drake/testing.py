"""Test doubles and reference implementations, for this project's tests and yours.

- :class:`FailingSolver`: wraps a QP solver and makes chosen solves fail
  (a failure status or a non-finite solution), to exercise the filter's
  fallback (eq. 29).
- :class:`CorruptedBarrier`: a barrier whose value and derivatives turn
  non-finite after a number of evaluations (non-finite QP data).
- :func:`reference_tick`: one filter tick (eqs. 22-28) computed the
  straightforward way, to check an optimized tick against.
- :func:`reference_rows`: the rows (eqs. 22-24) one by one, each from its own
  point's kinematics, to check the row blocks (``barriers/blocks.py``) against.
- :class:`FilterHarness`: a standalone filter context with fixed inputs.

See ``docs/reliability.md`` for what each fault does to a run.
"""

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.solvers import (
    DaqpSolver,
    MathematicalProgram,
    MathematicalProgramResult,
    SolutionResult,
    Solve,
    SolverInterface,
)

from ptsf_drake.barriers import (
    Barrier,
    JointLimitBarrier,
    MovingBarrier,
    PointBarrier,
    motion_matrix,
)
from ptsf_drake.robot_terms import joint_damping
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.schedules import GainSchedule


class FailingSolver:
    """A QP solver whose chosen solves fail: fault injection for the filter.

    It solves with ``solver`` (default DAQP) and then, on the solves for which
    ``fail(call_index)`` is true, overwrites the result: either its status
    with ``result_code`` (for example ``kInfeasibleConstraints`` or
    ``kSolverSpecificError``) or, with ``nan_solution=True``, its solution
    with NaNs while the status still says solved. It offers the part of
    ``SolverInterface`` that ``SafetyFilter`` uses.

    Args:
        fail: which solves fail, by their index from 0 (default: every one).
        result_code: the reported status of a failed solve.
        nan_solution: report success with a non-finite solution instead.
        solver: the solver doing the work.
    """

    def __init__(
        self,
        *,
        fail: Callable[[int], bool] | None = None,
        result_code: SolutionResult = SolutionResult.kInfeasibleConstraints,
        nan_solution: bool = False,
        solver: SolverInterface | None = None,
    ):
        self._fail = fail if fail is not None else (lambda k: True)
        self._code = result_code
        self._nan = bool(nan_solution)
        self._solver = solver if solver is not None else DaqpSolver()
        self.calls = 0
        self.failures = 0

    def available(self) -> bool:
        return self._solver.available()

    def enabled(self) -> bool:
        return self._solver.enabled()

    def solver_id(self):
        return self._solver.solver_id()

    def Solve(
        self,
        prog: MathematicalProgram,
        initial_guess,
        solver_options,
        result: MathematicalProgramResult,
    ) -> None:
        self._solver.Solve(prog, initial_guess, solver_options, result)
        k, self.calls = self.calls, self.calls + 1
        if not self._fail(k):
            return
        self.failures += 1
        if self._nan:
            result.set_x_val(np.full(prog.num_vars(), np.nan))
        else:
            result.set_solution_result(self._code)


class CorruptedBarrier(Barrier):
    """Wraps a barrier; from evaluation ``after_calls`` on, returns NaNs.

    Counts calls of :meth:`value`. Models a broken user barrier or corrupted
    obstacle data (non-finite QP data).
    """

    def __init__(self, inner: Barrier, *, after_calls: int):
        self._inner = inner
        self.name = inner.name
        self.after_calls = int(after_calls)
        self.calls = 0

    @property
    def corrupted(self) -> bool:
        return self.calls > self.after_calls

    def value(self, p):
        self.calls += 1
        return math.nan if self.corrupted else self._inner.value(p)

    def gradient(self, p):
        g = self._inner.gradient(p)
        return np.full_like(g, np.nan) if self.corrupted else g

    def hessian(self, p):
        return self._inner.hessian(p)

    def distance(self, p):
        return self._inner.distance(p)


@dataclass
class ReferenceTick:
    """What one filter tick computes, done the straightforward way."""

    tau_safe: np.ndarray
    nu: np.ndarray
    nu_nom: np.ndarray
    A: np.ndarray
    a: np.ndarray
    h: np.ndarray
    hdot: np.ndarray
    active: np.ndarray
    delta_tau_norm: float
    sigma_min_J: float
    solver: str
    phases_s: tuple[float, float, float, float]
    """(robot terms, barrier rows, QP build and solve, output) in seconds."""


def reference_tick(
    plant: MultibodyPlant,
    context,
    barriers: Sequence[PointBarrier],
    schedule: GainSchedule,
    t: float,
    q: np.ndarray,
    v: np.ndarray,
    tau_nom: np.ndarray,
    *,
    solver: SolverInterface | None = None,
    active_tolerance: float = 1e-6,
) -> ReferenceTick:
    """One filter tick (eqs. 22-28) computed the straightforward way.

    Every term by its own plant call on ``context`` (a context of the
    continuous ``plant``), each barrier's point kinematics separately, the
    rows by the generic :meth:`Barrier.fill_row` (from the shape's value,
    gradient and Hessian, whatever closed form the shape has), and a new
    ``MathematicalProgram`` solved with ``Solve()`` (or ``solver.Solve`` when
    a solver is given). This is the
    benchmark's naive tick and the tests' reference for the optimized one.
    Raises RuntimeError if the QP is not solved.
    """
    clock = time.perf_counter
    start = clock()
    plant.SetPositions(context, q)
    plant.SetVelocities(context, v)
    M = plant.CalcMassMatrix(context)
    damping = joint_damping(plant)
    bias = (
        plant.CalcBiasTerm(context)
        - plant.CalcGravityGeneralizedForces(context)
        + damping * v
    )
    world = plant.world_frame()
    kV = JacobianWrtVariable.kV
    kinematics = []
    for item in barriers:
        frame = plant.GetFrameByName(item.point.frame)
        p_BQ = np.asarray(item.point.p_BQ_m, dtype=float).reshape(3, 1)
        kinematics.append(
            _Kinematics(
                p=plant.CalcPointsPositions(context, frame, p_BQ, world)[:, 0],
                J=plant.CalcJacobianTranslationalVelocity(
                    context, kV, frame, p_BQ, world, world
                ),
                Jdot_v=plant.CalcBiasTranslationalAcceleration(
                    context, kV, frame, p_BQ, world, world
                )[:, 0],
            )
        )
    t_terms = clock()
    k1, k0 = schedule.gains(t)
    m, n = len(barriers), plant.num_velocities()
    A, a, h, hdot = np.zeros((m, n)), np.zeros(m), np.zeros(m), np.zeros(m)
    for i, (item, kin) in enumerate(zip(barriers, kinematics, strict=True)):
        K = motion_matrix(kin.J, kin.Jdot_v, v)
        h[i], hdot[i], hddot_drift = Barrier.fill_row(item.barrier, A[i], kin.p, K)
        a[i] = -hddot_drift - k1 * hdot[i] - k0 * h[i]  # eq. 23 (or 58)
    t_rows = clock()
    B = plant.MakeActuationMatrix()
    nu_nom = np.linalg.solve(M, B @ tau_nom - bias)  # eq. 27
    prog = MathematicalProgram()
    w = prog.NewContinuousVariables(n, "nu")
    prog.AddQuadraticCost(np.eye(n), -nu_nom, w, is_convex=True)  # eq. 25
    prog.AddLinearConstraint(A, a, np.full(m, np.inf), w)  # eq. 26
    result = Solve(prog) if solver is None else solver.Solve(prog)
    if not result.is_success():
        raise RuntimeError(
            f"the reference QP was not solved at t={t}: {result.get_solution_result()}"
        )
    nu = result.GetSolution(w)
    t_solve = clock()
    tau_safe = tau_nom + np.linalg.solve(B, M @ (nu - nu_nom))  # eq. 28
    slack = A @ nu - a
    active = slack <= active_tolerance * (1.0 + np.abs(a))
    points = []
    for item in barriers:
        if item.point not in points:
            points.append(item.point)
    J = np.vstack([kinematics[[b.point for b in barriers].index(p)].J for p in points])
    # Assumption 1's sigma_min: the m-th singular value of the m x n stacked J,
    # 0 when m > n (J cannot have full row rank).
    sigma = (
        0.0
        if J.shape[0] > J.shape[1]
        else float(np.linalg.svd(J, compute_uv=False)[-1])
    )
    end = clock()
    return ReferenceTick(
        tau_safe=tau_safe,
        nu=nu,
        nu_nom=nu_nom,
        A=A,
        a=a,
        h=h,
        hdot=hdot,
        active=active,
        delta_tau_norm=float(np.linalg.norm(tau_safe - tau_nom)),
        sigma_min_J=sigma,
        solver=result.get_solver_id().name(),
        phases_s=(t_terms - start, t_rows - t_terms, t_solve - t_rows, end - t_solve),
    )


def _point_kinematics(plant, context, point, v) -> tuple[np.ndarray, np.ndarray]:
    """(p, K = [J, Jdot v, J v]) of one control point, by its own plant calls."""
    world, kV = plant.world_frame(), JacobianWrtVariable.kV
    frame = plant.GetFrameByName(point.frame)
    p_BQ = np.asarray(point.p_BQ_m, dtype=float).reshape(3, 1)
    p = plant.CalcPointsPositions(context, frame, p_BQ, world)[:, 0]
    J = plant.CalcJacobianTranslationalVelocity(context, kV, frame, p_BQ, world, world)
    Jdot_v = plant.CalcBiasTranslationalAcceleration(
        context, kV, frame, p_BQ, world, world
    )[:, 0]
    return p, motion_matrix(J, Jdot_v, v)


def reference_rows(
    plant: MultibodyPlant,
    barriers: Sequence,
    q: np.ndarray,
    v: np.ndarray,
    motions: dict[str, np.ndarray] | None = None,
):
    """The rows of ``barriers`` at (q, v) one by one: ``(A, h, hdot, drift)``.

    Each row from its own point's kinematics (one set of plant calls per
    row) and the shape's :meth:`Barrier.fill_row`: a
    :class:`~ptsf_drake.barriers.PointBarrier` on a static shape at ``(p,
    K)``, on a moving one at ``p - c`` with ``K = [J, Jdot v - cddot, J v -
    cdot]`` (``motions[port] = (c, cdot, cddot)``); a
    :class:`~ptsf_drake.barriers.JointLimitBarrier` as ``b = sigma e_j``, ``h
    = sigma (q_j - limit)``, ``hdot = sigma v_j``, drift 0; any other object by
    its ``bind_row``. ``drift`` is hddot at nu = 0 (eq. 22); the gains are
    not added. The reference of ``tests/test_blocks.py`` for every block.
    """
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, q)
    plant.SetVelocities(context, v)
    m, n = len(barriers), plant.num_velocities()
    A, out = np.zeros((m, n)), np.zeros((3, m))
    motions = motions or {}
    for i, item in enumerate(barriers):
        if isinstance(item, PointBarrier):
            p, K = _point_kinematics(plant, context, item.point, v)
            shape = item.barrier
            if isinstance(shape, MovingBarrier):
                motion = np.asarray(motions[shape.motion_port], dtype=float)
                K = K.copy(order="F")
                K[:, -2] -= motion[6:9]
                K[:, -1] -= motion[3:6]
                p, shape = p - motion[0:3], shape.shape
            out[:, i] = shape.fill_row(A[i], p, K)
        elif isinstance(item, JointLimitBarrier):
            j, sigma = item.resolve(plant), item.sign
            A[i, j] = sigma
            out[:, i] = (sigma * (float(q[j]) - item.limit), sigma * float(v[j]), 0)
        else:
            points = []
            ports = getattr(item, "input_ports", None)
            fill_row = (
                item.bind_row(plant, points, motions)
                if callable(ports) and ports()
                else item.bind_row(plant, points)
            )
            kin = [_point_kinematics(plant, context, cp, v) for cp in points]
            P, K = [k[0] for k in kin], [k[1] for k in kin]
            out[:, i] = fill_row(A[i], q, v, P, K)
    return A, out[0], out[1], out[2]


@dataclass
class _Kinematics:
    p: np.ndarray
    J: np.ndarray
    Jdot_v: np.ndarray


class FilterHarness:
    """A standalone context of a ``SafetyFilter`` with fixed inputs.

    ``Tick`` runs the filter's periodic update (through the framework, as in a
    simulation) at one (t, state, nominal torque) and returns the new discrete
    state; its duration is recorded by the filter itself when it was built
    with ``record_timing=True`` (:meth:`tick_seconds`, :meth:`tick_phases`).
    """

    def __init__(self, safety_filter: SafetyFilter):
        self.system = safety_filter
        self.context = safety_filter.CreateDefaultContext()

    def Tick(self, t, q, v, tau_nom, nu_nom=None):
        """One tick; ``nu_nom`` (optional) feeds ``nominal_acceleration``."""
        sf = self.system
        self.context.SetTime(t)
        sf.get_state_input_port().FixValue(self.context, np.concatenate([q, v]))
        sf.get_nominal_torque_input_port().FixValue(self.context, tau_nom)
        if nu_nom is not None:
            sf.get_nominal_acceleration_input_port().FixValue(self.context, nu_nom)
        return sf.EvalUniquePeriodicDiscreteUpdate(self.context)

    def tick_seconds(self) -> np.ndarray:
        return self.system.tick_durations_s(self.context)

    def tick_phases(self) -> dict[str, np.ndarray]:
        return self.system.tick_phases_s(self.context)

    def safe_torque(self, values) -> np.ndarray:
        return values.get_vector(0).value().copy()

    def diagnostics(self, values) -> dict[str, np.ndarray]:
        diag = values.get_vector(1).value()
        return {k: diag[s].copy() for k, s in self.system.diagnostics_slices().items()}
