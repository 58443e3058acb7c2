"""Benchmark of the safety filter and the 6-s closed loop on the paper scenario.

Prints, all measured in one run so that the ratios hold on any machine:

  - the filter tick (median, 99th percentile), split into robot terms (M, C v,
    G, F, p, J, Jdot v), barrier rows, QP update and QP solve, as the filter
    itself records it during the closed loop (the same instrumentation as
    ``summary.json``'s ``filter_tick_median_us``);
  - the nominal controller's tick, split the same way;
  - the 6-s closed loop's wall time (``summary.json``'s ``wall_time_s``) and its
    ratio to a plant-only simulation (same plant, same step, zero torque);
  - the same loop with ``--robust`` (observer, margin, torque limits) and its
    ratio to the paper's loop, the two alternated run by run;
  - where the closed loop's time goes per tick beyond the plant step (the
    plant replaying the loop's torque): the filter tick, the filter's update
    outside it, the nominal controller, the reference, the loggers and the
    framework (:func:`measure_loop_breakdown`);
  - the ratio of a naive filter tick (a new ``MathematicalProgram`` per tick,
    solved with ``Solve()``) to the project's, on the same logged states,
    in alternating blocks;
  - the cost of each binding call of a tick, in tick order;
  - the peak resident memory of a process that runs the 6-s closed loop.

The machine may be shared: every figure is repeated and reported with its
spread (min-max over the repeats). Takes about 30 s.

Examples:

  python -m ptsf_drake.tools.bench
  python -m ptsf_drake.tools.bench --repeats 5 --json bench.json
  python -m ptsf_drake.tools.bench --scale     # ptsf_drake/tools/scale_bench.py
  python -m ptsf_drake.tools.bench --velocity  # ptsf_drake/tools/velocity_tick.py
  python -m ptsf_drake.tools.bench --guard     # ptsf_drake/tools/guard_tick.py
"""

import argparse
import contextlib
import functools
import os
import platform
import resource
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable, MultibodyForces
from pydrake.solvers import (
    DaqpSolver,
    LinearConstraint,
    MathematicalProgram,
    MathematicalProgramResult,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from ptsf_drake.barriers import motion_matrix
from ptsf_drake.baxter.diagram import (
    AddReferenceAndController,
    AddStudyPlant,
    AddStudySafetyFilter,
    ConnectClosedLoop,
    MakeControllerPlant,
    MakeStudyDiagram,
)
from ptsf_drake.baxter.model import AddBaxterPlantSceneGraph
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
from ptsf_drake.cli import make_parser, positive_int, write_json
from ptsf_drake.nominal import PrescribedTimeController
from ptsf_drake.reference import ParabolicReference
from ptsf_drake.safety_filter import SafetyFilter
from ptsf_drake.testing import FilterHarness, reference_tick
from ptsf_drake.tools import guard_tick, scale_bench, velocity_tick

TARGET_FILTER_TICK_US = 50.0
TARGET_CLOSED_LOOP_RATIO = 2.0
TARGET_NAIVE_RATIO = 5.0
TARGET_ROBUST_RATIO = 1.3


# ---- the measurements ------------------------------------------------------


class _EmptyController(LeafSystem):
    """A Python system with the filter's event structure and no work: reads
    the state every period and holds a zero torque."""

    def __init__(self, n: int, period_s: float):
        super().__init__()
        self._state = self.DeclareVectorInputPort("state", 2 * n)
        index = self.DeclareDiscreteState(n)
        self.DeclarePeriodicDiscreteUpdateEvent(period_s, 0.0, self._Update)
        self.DeclareStateOutputPort("torque", index)

    def _Update(self, context, discrete_state):
        self._state.Eval(context)


def plant_only_seconds(scenario: Scenario, *, python_controller: bool = False):
    """Wall time of simulating the plant with zero torque: the closed loop's
    plant (step, geometry, start) and duration; Initialize + AdvanceTo only,
    as :func:`ptsf_drake.baxter.simulation.simulate` measures. ``python_controller``:
    the zero torque comes from an empty Python LeafSystem sampled like the
    filter (the cost of the Python framework alone)."""
    builder = DiagramBuilder()
    plant, _ = AddBaxterPlantSceneGraph(builder, scenario.time_step_s)
    if not scenario.torque_saturation:
        for index in plant.GetJointActuatorIndices():
            plant.get_joint_actuator(index).set_effort_limit(np.inf)
    plant.Finalize()
    plant.SetDefaultPositions(
        np.asarray(scenario.q_start) + np.asarray(scenario.initial_offset_rad)
    )
    if python_controller:
        zero = builder.AddSystem(
            _EmptyController(plant.num_actuators(), scenario.control_period_s)
        )
        builder.Connect(plant.get_state_output_port(), zero.get_input_port())
    else:
        zero = builder.AddSystem(ConstantVectorSource(np.zeros(plant.num_actuators())))
    builder.Connect(zero.get_output_port(), plant.get_actuation_input_port())
    simulator = Simulator(builder.Build())
    period = scenario.control_period_s
    t_end = round(scenario.sim_duration_s / period) * period
    start = time.perf_counter()
    simulator.Initialize()
    simulator.AdvanceTo(t_end)
    return time.perf_counter() - start


def _stats_us(x) -> dict:
    x = np.asarray(x) * 1e6
    if x.size == 0:
        return {"median_us": float("nan"), "p99_us": float("nan")}
    return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99))}


def _spread(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())}


def measure_closed_loop(scenario: Scenario, repeats: int) -> tuple[dict, object]:
    """Alternates plant-only and closed-loop runs; returns (figures, last log)."""
    plant_s, loop_s, ratios, per_run, empty_s = [], [], [], [], []
    ticks, phases, nominal, nominal_phases = [], [], [], []
    log = None
    for _ in range(repeats):
        plant_s.append(plant_only_seconds(scenario))
        empty_s.append(plant_only_seconds(scenario, python_controller=True))
        log = simulate(scenario)
        loop_s.append(log.wall_time_s)
        ratios.append(loop_s[-1] / plant_s[-1])
        ticks.append(log.tick_durations_s)
        per_run.append(float(np.median(log.tick_durations_s) * 1e6))
        phases.append(log.filter_tick_phases_s)
        nominal.append(log.nominal_tick_durations_s)
        nominal_phases.append(log.nominal_tick_phases_s)
    # Where the closed loop's extra time goes, per tick (means over the runs).
    n_ticks = np.array([t.size for t in ticks])
    extra_us = (np.array(loop_s) - np.array(plant_s)) / n_ticks * 1e6
    filter_mean_us = np.array([t.mean() for t in ticks]) * 1e6
    nominal_mean_us = np.array([t.mean() for t in nominal]) * 1e6
    all_ticks = np.concatenate(ticks)
    solved = np.concatenate([p["qp_solve"] for p in phases]) > 0
    figures = {
        "plant_only_s": _spread(plant_s),
        "closed_loop_s": _spread(loop_s),
        "plant_empty_python_controller_s": _spread(empty_s),
        "empty_python_controller_ratio": _spread(np.array(empty_s) / np.array(plant_s)),
        "closed_loop_ratio": _spread(ratios),
        "extra_per_tick_us": {
            "closed_loop_minus_plant": _spread(extra_us),
            "filter_tick_mean": _spread(filter_mean_us),
            "nominal_tick_mean": _spread(nominal_mean_us),
            "rest": _spread(extra_us - filter_mean_us - nominal_mean_us),
        },
        "filter_tick": _stats_us(all_ticks),
        "filter_tick_qp_solved": _stats_us(all_ticks[solved]),
        "filter_tick_qp_skipped": _stats_us(all_ticks[~solved]),
        "fraction_qp_solved": float(solved.mean()),
        "filter_tick_median_us_per_run": _spread(per_run),
        "filter_phases": {
            k: _stats_us(np.concatenate([p[k] for p in phases])) for k in phases[0]
        },
        "nominal_tick": _stats_us(np.concatenate(nominal)),
        "nominal_phases": {
            k: _stats_us(np.concatenate([p[k] for p in nominal_phases]))
            for k in nominal_phases[0]
        },
    }
    return figures, log


def measure_robust_cost(scenario: Scenario, repeats: int, slice_s: float = 0.1) -> dict:
    """The 6-s loop with ``robust`` against the paper's, advanced side by side.

    Both diagrams are simulated in alternating slices of ``slice_s`` (the
    paper's slice, then the same slice with ``robust``), so that a burst of
    load on a shared machine falls on both; per repeat the ratio is the sum
    of the robust slices' wall time over the paper's, and the median ratio
    of the slices is reported too (robust to a slice that was preempted).
    """
    sums, slice_ratios = [], []
    robust = replace(scenario, robust=True)
    for _ in range(repeats):
        simulators = []
        for sc in (scenario, robust):
            study = MakeStudyDiagram(sc)
            simulator = Simulator(study.diagram)
            study.SetInitialState(simulator.get_mutable_context())
            simulator.Initialize()
            simulators.append(simulator)
        n_slices = round(scenario.sim_duration_s / slice_s)
        seconds = np.zeros((n_slices, 2))
        for i in range(n_slices):
            t = min((i + 1) * slice_s, scenario.sim_duration_s)
            for j, simulator in enumerate(simulators):
                start = time.perf_counter()
                simulator.AdvanceTo(t)
                seconds[i, j] = time.perf_counter() - start
        paper_s, robust_s = seconds.sum(axis=0)
        sums.append((paper_s, robust_s))
        slice_ratios.append(float(np.median(seconds[:, 1] / seconds[:, 0])))
    sums = np.array(sums)
    return {
        "slice_s": slice_s,
        "paper_s": _spread(sums[:, 0]),
        "robust_s": _spread(sums[:, 1]),
        "ratio": _spread(sums[:, 1] / sums[:, 0]),
        "median_slice_ratio": _spread(slice_ratios),
    }


def measure_naive(scenario: Scenario, log, n_states: int, repeats: int) -> dict:
    """Naive and project ticks on the same logged states, in alternating
    blocks of all states."""
    study = MakeStudyDiagram(scenario)
    sf = study.safety_filter
    plant = study.controller_plant
    context = plant.CreateDefaultContext()
    rows = np.linspace(0, log.t.size - 1, min(n_states, log.t.size)).astype(int)
    # The project's tick as in the study diagram (nu_nom from the controller's
    # acceleration output) and with nominal_torque alone (eq. 27 in the tick).
    with_nu, torque_only = FilterHarness(sf), FilterHarness(sf)
    naive_s, naive_phases, max_diff, solver = [], [], 0.0, ""
    # Alternate blocks (all states naive, then all project) so that the
    # naive tick's allocations do not slow the project's tick it precedes.
    for _ in range(repeats):
        refs = []
        for k in rows:
            args = (log.t[k], log.q[k], log.v[k], log.tau_nominal[k])
            ref = reference_tick(plant, context, sf.barriers, sf.schedule, *args)
            refs.append(ref)
            naive_s.append(sum(ref.phases_s))
            naive_phases.append(ref.phases_s)
            solver = ref.solver
        taus_a = [
            with_nu.safe_torque(
                with_nu.Tick(log.t[k], log.q[k], log.v[k], log.tau_nominal[k], r.nu_nom)
            )
            for k, r in zip(rows, refs, strict=True)
        ]
        taus_b = [
            torque_only.safe_torque(
                torque_only.Tick(log.t[k], log.q[k], log.v[k], log.tau_nominal[k])
            )
            for k in rows
        ]
        for r, ta, tb in zip(refs, taus_a, taus_b, strict=True):
            diff = max(np.abs(ta - r.tau_safe).max(), np.abs(tb - r.tau_safe).max())
            max_diff = max(max_diff, float(diff))
    project = with_nu.tick_seconds()
    eq27 = torque_only.tick_seconds()
    naive_phases = np.array(naive_phases)
    names = ("robot_terms", "barrier_rows", "qp_build_and_solve", "output")
    return {
        "states": int(rows.size),
        "repeats": repeats,
        "naive_solver": solver,
        "naive_tick": _stats_us(naive_s),
        "naive_phases": {n: _stats_us(naive_phases[:, i]) for i, n in enumerate(names)},
        "project_tick": _stats_us(project),
        "project_tick_eq27": _stats_us(eq27),
        "ratio": float(np.median(naive_s) / np.median(project)),
        "ratio_eq27": float(np.median(naive_s) / np.median(eq27)),
        "max_abs_tau_difference_nm": max_diff,
    }


def measure_calls(scenario: Scenario, log, n_states: int) -> dict:
    """Median cost of each call of the project's tick, timed in tick order."""
    study = MakeStudyDiagram(scenario)
    sf = study.safety_filter
    plant = study.controller_plant
    ctx = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(sf.barriers[0].point.frame)
    p_BQ = np.asarray(sf.barriers[0].point.p_BQ_m, dtype=float).reshape(3, 1)
    world, kV = plant.world_frame(), JacobianWrtVariable.kV
    forces = MultibodyForces(plant)
    n, m = plant.num_velocities(), len(sf.barriers)
    prog = MathematicalProgram()
    w = prog.NewContinuousVariables(n)
    prog.AddQuadraticCost(np.eye(n), np.zeros(n), w, is_convex=True)
    cost = prog.AddLinearCost(np.zeros(n), 0.0, w).evaluator()
    A = np.zeros((m, n), order="F")
    lb, ub = np.zeros(m), np.full(m, np.inf)
    constraint: LinearConstraint = prog.AddLinearConstraint(A, lb, ub, w).evaluator()
    solver = DaqpSolver()
    result = MathematicalProgramResult()
    barrier = sf.barriers[0].barrier
    K = np.zeros((3, n + 2), order="F")
    zero = np.zeros(n)
    k1, k0 = 1.0, 1.0
    names = [
        "SetPositionsAndVelocities",
        "CalcMassMatrix",
        "CalcForceElementsContribution (nominal)",
        "CalcInverseDynamics (nominal)",
        "CalcPointsPositions",
        "CalcJacobianTranslationalVelocity",
        "CalcBiasTranslationalAcceleration",
        "numpy 3x7 @ 7 (one small op)",
        "motion_matrix (K = [J, Jdot v, J v])",
        "barrier.fill_row (one row, eqs. 22-24)",
        "LinearCost.UpdateCoefficients",
        "LinearConstraint.UpdateCoefficients",
        "DaqpSolver.Solve (reused result)",
        "result.get_x_val",
        "time.perf_counter",
    ]
    rows = np.linspace(0, log.t.size - 1, min(n_states, log.t.size)).astype(int)
    clock = time.perf_counter
    samples = []
    for k in rows:
        x = np.concatenate([log.q[k], log.v[k]])
        t = [clock()]
        plant.SetPositionsAndVelocities(ctx, x)
        t.append(clock())
        M = plant.CalcMassMatrix(ctx)
        t.append(clock())
        plant.CalcForceElementsContribution(ctx, forces)
        t.append(clock())
        bias = plant.CalcInverseDynamics(ctx, zero, forces)
        t.append(clock())
        p = plant.CalcPointsPositions(ctx, frame, p_BQ, world)[:, 0]
        t.append(clock())
        J = plant.CalcJacobianTranslationalVelocity(ctx, kV, frame, p_BQ, world, world)
        t.append(clock())
        Jdot_v = plant.CalcBiasTranslationalAcceleration(
            ctx, kV, frame, p_BQ, world, world
        )[:, 0]
        t.append(clock())
        J @ log.v[k]
        t.append(clock())
        motion_matrix(J, Jdot_v, log.v[k], out=K)
        t.append(clock())
        h, hdot, hddot_drift = barrier.fill_row(A[0], p, K)
        t.append(clock())
        nu_nom = np.linalg.solve(M, log.tau_nominal[k] - bias)
        lb[0] = -hddot_drift - k1 * hdot - k0 * h
        t.append(clock())
        cost.UpdateCoefficients(-nu_nom)
        t.append(clock())
        constraint.UpdateCoefficients(A, lb, ub)
        t.append(clock())
        solver.Solve(prog, None, None, result)
        t.append(clock())
        result.get_x_val()
        t.append(clock())
        t.append(clock())
        d = np.diff(t)
        # Drop the untimed arithmetic between the row and the cost update.
        samples.append(np.delete(d, 10))
    times = np.array(samples)
    return {name: float(np.median(times[:, i]) * 1e6) for i, name in enumerate(names)}


# ---- where the closed loop's time goes, beyond the plant step ----------------


@contextlib.contextmanager
def _exclusive_timers(groups: dict[str, list[tuple[type, str]]]):
    """Replaces each ``(class, method)`` of ``groups`` by a wrapper that adds
    its exclusive wall time (minus that of the wrapped calls nested in it) to
    ``totals[group]``; yields ``totals``. Systems built inside the block keep
    the wrappers (Drake binds their callbacks when they are declared); the
    classes are restored on exit."""
    totals = dict.fromkeys(groups, 0.0)
    nested: list[float] = []
    clock = time.perf_counter

    def wrap(method, group):
        @functools.wraps(method)
        def timed(*args, **kwargs):
            nested.append(0.0)
            start = clock()
            try:
                return method(*args, **kwargs)
            finally:
                elapsed = clock() - start
                totals[group] += elapsed - nested.pop()
                if nested:
                    nested[-1] += elapsed

        return timed

    saved = []
    for group, methods in groups.items():
        for cls, name in methods:
            saved.append((cls, name, cls.__dict__[name]))
            setattr(cls, name, wrap(cls.__dict__[name], group))
    try:
        yield totals
    finally:
        for cls, name, method in saved:
            setattr(cls, name, method)


def _loop_callbacks() -> dict[str, list[tuple[type, str]]]:
    """The Python callbacks of the paper's closed loop, by system."""
    return {
        "filter_update": [(SafetyFilter, "_Update")],
        "nominal": [
            (PrescribedTimeController, "_CalcTorque"),
            (PrescribedTimeController, "_CalcAccelerationOutput"),
        ],
        "reference": [
            (ParabolicReference, name)
            for name in ("_CalcQ", "_CalcV", "_CalcVdot", "_CalcDesired")
            if name in ParabolicReference.__dict__
        ],
    }


def _plant_simulator(scenario: Scenario, python_controller: bool) -> Simulator:
    """The plant-only diagram of :func:`plant_only_seconds`, initialized."""
    builder = DiagramBuilder()
    plant, _ = AddBaxterPlantSceneGraph(builder, scenario.time_step_s)
    for index in plant.GetJointActuatorIndices():
        plant.get_joint_actuator(index).set_effort_limit(np.inf)
    plant.Finalize()
    plant.SetDefaultPositions(np.asarray(scenario.q_start))
    if python_controller:
        zero = builder.AddSystem(
            _EmptyController(plant.num_actuators(), scenario.control_period_s)
        )
        builder.Connect(plant.get_state_output_port(), zero.get_input_port())
    else:
        zero = builder.AddSystem(ConstantVectorSource(np.zeros(plant.num_actuators())))
    builder.Connect(zero.get_output_port(), plant.get_actuation_input_port())
    simulator = Simulator(builder.Build())
    simulator.Initialize()
    return simulator


def _set_start(plant, context, scenario: Scenario) -> None:
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.SetPositions(
        plant_context,
        np.asarray(scenario.q_start) + np.asarray(scenario.initial_offset_rad),
    )
    plant.SetVelocities(plant_context, np.asarray(scenario.initial_velocity_rad_s))


def _replay_simulator(scenario: Scenario, t: np.ndarray, tau: np.ndarray):
    """The study's plant driven by a logged torque (rows of ``tau`` at times
    ``t``, held) from a C++ source: the plant's own cost on the loop's
    motion. Initialized; returns (simulator, plant)."""
    builder = DiagramBuilder()
    plant, _ = AddStudyPlant(builder, scenario)
    source = builder.AddSystem(
        TrajectorySource(PiecewisePolynomial.ZeroOrderHold(t, tau.T))
    )
    builder.Connect(source.get_output_port(), plant.get_actuation_input_port())
    simulator = Simulator(builder.Build())
    _set_start(plant, simulator.get_mutable_context(), scenario)
    simulator.Initialize()
    return simulator, plant


def _loop_simulator(scenario: Scenario, loggers: bool):
    """The study's closed loop (``MakeStudyDiagram``; ``loggers=False``: the
    same loop without its three loggers), initialized; and its study."""
    if loggers:
        study = MakeStudyDiagram(scenario)
        simulator = Simulator(study.diagram)
        study.SetInitialState(simulator.get_mutable_context())
        simulator.Initialize()
        return simulator, study
    builder = DiagramBuilder()
    plant, _ = AddStudyPlant(builder, scenario)
    controller_plant = MakeControllerPlant()
    _, nominal = AddReferenceAndController(builder, scenario, controller_plant)
    safety_filter = AddStudySafetyFilter(builder, scenario, controller_plant)
    ConnectClosedLoop(
        builder,
        plant=plant,
        measured_state=plant.get_state_output_port(),
        nominal=nominal,
        safety_filter=safety_filter,
    )
    simulator = Simulator(builder.Build())
    _set_start(plant, simulator.get_mutable_context(), scenario)
    simulator.Initialize()
    return simulator, None


def measure_loop_breakdown(
    scenario: Scenario, repeats: int, slice_s: float = 0.1
) -> dict:
    """Where the closed loop's time goes, per tick, beyond the plant step.

    Per repeat, six simulators are advanced side by side in slices of
    ``slice_s`` (so a burst of load falls on all): the plant replaying the
    loop's logged safe torque from a C++ source (the plant step on the
    loop's own motion), the plant alone with zero torque (the bench's
    "plant only": the arm falls onto its joint limits, where the discrete
    plant's steps cost several times more), the same with an empty Python controller
    sampled like the filter, the closed loop without its loggers, the study's
    closed loop, and that loop with exclusive timers on every Python
    callback (the filter's update, the nominal controller's two outputs,
    the reference's outputs). Per tick (us, medians over the repeats):
    ``plant_step``, ``filter_tick`` (as the filter records it),
    ``filter_outside_tick`` (its update minus the tick: reading the inputs,
    the context, bookkeeping), ``nominal_controller``, ``reference``
    (exclusive times), ``loggers`` (the loop minus the loop without them)
    and ``framework`` (the rest: event dispatch, entering and leaving the
    Python callbacks, port plumbing). They add up to the closed loop; each
    is also given in plant steps (``x_plant``, of the replayed plant). The
    timers' own cost (``loop_timed`` against ``loop``) is in the callbacks'
    figures, so ``framework`` is an estimate low by about that much.
    """
    log = simulate(scenario)
    rows: list[dict] = []
    replay_error = 0.0
    for _ in range(repeats):
        with _exclusive_timers(_loop_callbacks()) as totals:
            timed, timed_study = _loop_simulator(scenario, loggers=True)
        replay, replay_plant = _replay_simulator(scenario, log.t, log.tau_safe)
        sims = {
            "plant": replay,
            "plant_zero_torque": _plant_simulator(scenario, python_controller=False),
            "plant_python_controller": _plant_simulator(
                scenario, python_controller=True
            ),
            "loop_without_loggers": _loop_simulator(scenario, loggers=False)[0],
            "loop": _loop_simulator(scenario, loggers=True)[0],
            "loop_timed": timed,
        }
        seconds = dict.fromkeys(sims, 0.0)
        period = scenario.control_period_s
        t_end = round(scenario.sim_duration_s / period) * period
        n_slices = max(1, round(t_end / slice_s))
        for i in range(n_slices):
            t = t_end if i == n_slices - 1 else (i + 1) * slice_s
            for name, simulator in sims.items():
                start = time.perf_counter()
                simulator.AdvanceTo(t)
                seconds[name] += time.perf_counter() - start
        q_replay = replay_plant.GetPositions(
            replay_plant.GetMyContextFromRoot(replay.get_context())
        )
        replay_error = max(replay_error, float(np.abs(q_replay - log.q[-1]).max()))
        sf = timed_study.safety_filter
        filter_context = sf.GetMyContextFromRoot(timed.get_context())
        ticks = sf.tick_durations_s(filter_context)
        us = 1e6 / ticks.size
        plant_us = seconds["plant"] * us
        row = {
            "plant_step": plant_us,
            "filter_tick": ticks.sum() * us,
            "filter_outside_tick": (totals["filter_update"] - ticks.sum()) * us,
            "nominal_controller": totals["nominal"] * us,
            "reference": totals["reference"] * us,
            "loggers": (seconds["loop"] - seconds["loop_without_loggers"]) * us,
        }
        callbacks = sum(totals.values()) * us
        row["framework"] = (seconds["loop_without_loggers"] * us - plant_us) - callbacks
        row["loop"] = seconds["loop"] * us
        row["loop_timed"] = seconds["loop_timed"] * us
        row["plant_zero_torque"] = seconds["plant_zero_torque"] * us
        row["empty_python_controller"] = (
            seconds["plant_python_controller"] - seconds["plant_zero_torque"]
        ) * us
        rows.append(row)
    per_tick = {k: _spread([r[k] for r in rows]) for k in rows[0]}
    x_plant = {k: _spread([r[k] / r["plant_step"] for r in rows]) for k in rows[0]}
    return {
        "slice_s": slice_s,
        "repeats": repeats,
        "per_tick_us": per_tick,
        "x_plant": x_plant,
        "closed_loop_over_zero_torque_plant": _spread(
            [r["loop"] / r["plant_zero_torque"] for r in rows]
        ),
        "replay_final_q_error_rad": replay_error,
    }


#: The parts of :func:`measure_loop_breakdown`, in the order they add up.
BREAKDOWN_PARTS = (
    "plant_step",
    "filter_tick",
    "filter_outside_tick",
    "nominal_controller",
    "reference",
    "loggers",
    "framework",
)


def format_breakdown(res: dict) -> list[str]:
    """The report's lines for :func:`measure_loop_breakdown`."""
    per, x = res["per_tick_us"], res["x_plant"]
    lines = [
        f"where the closed loop's time goes, per tick ({res['repeats']} runs side "
        f"by side in {res['slice_s']:g}-s slices; median [min .. max]):",
        f"  {'part':<24} {'us':>7} {'x plant step':>14}",
    ]
    for k in BREAKDOWN_PARTS:
        lines.append(
            f"  {k:<24} {per[k]['median']:7.1f} {x[k]['median']:8.2f} "
            f"[{x[k]['min']:.2f} .. {x[k]['max']:.2f}]"
        )
    lines += [
        f"  {'= closed loop':<24} {per['loop']['median']:7.1f} "
        f"{x['loop']['median']:8.2f} [{x['loop']['min']:.2f} .. "
        f"{x['loop']['max']:.2f}]",
        f"  (plant step: the plant replaying the loop's torque; with the timers "
        f"the loop is {x['loop_timed']['median']:.2f} x)",
        f"  the bench's plant only (zero torque, on its joint limits): "
        f"{per['plant_zero_torque']['median']:.1f} us = "
        f"{x['plant_zero_torque']['median']:.2f} x the loop's plant step; closed "
        f"loop / it {res['closed_loop_over_zero_torque_plant']['median']:.2f}",
        f"  an empty Python controller on that plant adds "
        f"{per['empty_python_controller']['median']:.1f} us a tick",
    ]
    return lines


_RSS_CODE = """
import resource, sys
from ptsf_drake.barriers import motion_matrix
from ptsf_drake.baxter.diagram import (
    AddReferenceAndController,
    AddStudyPlant,
    AddStudySafetyFilter,
    ConnectClosedLoop,
    MakeControllerPlant,
    MakeStudyDiagram,
)
from ptsf_drake.baxter.scenario import Scenario
from ptsf_drake.baxter.simulation import simulate
study = MakeStudyDiagram(Scenario())
if sys.argv[1] == "run":
    simulate(study=study)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def measure_peak_rss() -> dict:
    """Peak RSS (MiB) of a fresh process that builds the diagram, with and
    without running the 6-s closed loop."""
    out = {}
    for mode in ("build", "run"):
        proc = subprocess.run(
            [sys.executable, "-c", _RSS_CODE, mode],
            capture_output=True,
            text=True,
            check=True,
        )
        out[f"{mode}_mib"] = int(proc.stdout.split()[-1]) / 1024.0  # kB on Linux
    out["run_minus_build_mib"] = out["run_mib"] - out["build_mib"]
    return out


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import pydrake

    drake_version = getattr(pydrake, "__version__", "")
    if not drake_version:
        from importlib.metadata import version

        drake_version = version("drake")
    return {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "load_average_1min": os.getloadavg()[0],
        "python": platform.python_version(),
        "drake": drake_version,
        "numpy": np.__version__,
    }


# ---- the report ------------------------------------------------------------


def _verdict(ok: bool) -> str:
    return "meets target" if ok else "MISSES target"


def format_report(res: dict) -> str:
    mc, cl, nv = res["machine"], res["closed_loop"], res["naive"]
    lines = [
        f"machine: {mc['cpu']}, {mc['cpus']} CPUs, load {mc['load_average_1min']:.2f}"
        f" (at start), Python {mc['python']}, Drake {mc['drake']}",
        f"closed loop: {res['repeats']} runs of the paper scenario "
        f"({res['scenario']}); min..max over the runs in brackets",
        "",
        "filter tick (in the closed loop)   median     p99",
    ]

    def row(name, st):
        return f"  {name:<32} {st['median_us']:7.1f} {st['p99_us']:7.1f} us"

    lines.append(row("total", cl["filter_tick"]))
    for k, st in cl["filter_phases"].items():
        lines.append(row(k, st))
    lines.append(
        row(
            f"ticks with the QP ({100 * cl['fraction_qp_solved']:.0f} %)",
            cl["filter_tick_qp_solved"],
        )
    )
    lines.append(row("ticks where nu_nom is feasible", cl["filter_tick_qp_skipped"]))
    pr = cl["filter_tick_median_us_per_run"]
    lines.append(f"  per-run medians: [{pr['min']:.1f} .. {pr['max']:.1f}] us")
    lines += ["", "nominal controller tick            median     p99"]
    lines.append(row("total", cl["nominal_tick"]))
    for k, st in cl["nominal_phases"].items():
        lines.append(row(k, st))
    ps, cs, r = cl["plant_only_s"], cl["closed_loop_s"], cl["closed_loop_ratio"]
    rb = res["robust"]
    rs, rr = rb["robust_s"], rb["ratio"]
    lines += [
        "",
        f"6-s closed loop wall time   {cs['median']:6.3f} s "
        f"[{cs['min']:.3f} .. {cs['max']:.3f}]",
        f"plant-only, zero torque     {ps['median']:6.3f} s "
        f"[{ps['min']:.3f} .. {ps['max']:.3f}]",
        f"closed loop / plant only    {r['median']:6.2f}   "
        f"[{r['min']:.2f} .. {r['max']:.2f}]",
        "per tick, closed loop minus plant only (means; median over runs):",
        *(
            f"  {k:<32} {v['median']:7.1f} us [{v['min']:.1f} .. {v['max']:.1f}]"
            for k, v in cl["extra_per_tick_us"].items()
        ),
        "  (rest: input ports, the reference, event dispatch, loggers)",
        f"with --robust, side by side in {rb['slice_s']:g}-s slices "
        f"({res['repeats']} runs): paper {rb['paper_s']['median']:.3f} s, "
        f"robust {rs['median']:.3f} s",
        f"--robust / paper            {rr['median']:6.2f}   "
        f"[{rr['min']:.2f} .. {rr['max']:.2f}], median slice ratio "
        f"{rb['median_slice_ratio']['median']:.2f}",
        f"plant + empty Python controller sampled at 1 kHz: "
        f"{cl['plant_empty_python_controller_s']['median']:.3f} s, "
        f"{cl['empty_python_controller_ratio']['median']:.2f} x plant only",
        "",
        *(format_breakdown(res["breakdown"]) if "breakdown" in res else []),
        "",
        f"naive tick ({nv['naive_solver']} via Solve(), new program per tick), "
        f"{nv['states']} logged states x {nv['repeats']}, alternating blocks:",
        row("naive", nv["naive_tick"]),
    ]
    for k, st in nv["naive_phases"].items():
        lines.append(row("  " + k, st))
    lines += [
        row("project (as in the diagram)", nv["project_tick"]),
        row("project, nominal_torque only", nv["project_tick_eq27"]),
        f"  naive / project            {nv['ratio']:6.1f} x "
        f"({nv['ratio_eq27']:.1f} x with nominal_torque only)",
        f"  max |tau_safe difference|  {nv['max_abs_tau_difference_nm']:.1e} N m "
        "(naive solver's tolerance)",
        "",
        "calls of one tick, in tick order (median us):",
    ]
    for k, val in res["calls"].items():
        lines.append(f"  {k:<40} {val:6.2f}")
    rss = res["peak_rss"]
    lines += [
        "",
        f"peak RSS: {rss['run_mib']:.0f} MiB for a process running the 6-s loop "
        f"({rss['build_mib']:.0f} MiB building the diagram only, "
        f"+{rss['run_minus_build_mib']:.0f} MiB for the run)",
        "",
        "targets:",
        f"  filter tick median {cl['filter_tick']['median_us']:.1f} us <= "
        f"{TARGET_FILTER_TICK_US:g} us: "
        + _verdict(cl["filter_tick"]["median_us"] <= TARGET_FILTER_TICK_US),
        f"  closed loop / plant only {r['median']:.2f} <= "
        f"{TARGET_CLOSED_LOOP_RATIO:g}: "
        + _verdict(r["median"] <= TARGET_CLOSED_LOOP_RATIO),
        f"  naive / project {nv['ratio']:.1f} >= {TARGET_NAIVE_RATIO:g}: "
        + _verdict(nv["ratio"] >= TARGET_NAIVE_RATIO),
        f"  --robust / paper {rr['median']:.2f} <= {TARGET_ROBUST_RATIO:g}: "
        + _verdict(rr["median"] <= TARGET_ROBUST_RATIO),
        f"bench wall time {res['bench_seconds']:.1f} s",
    ]
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    parser = make_parser("python -m ptsf_drake.tools.bench", __doc__)
    parser.add_argument(
        "--repeats",
        type=positive_int,
        default=5,
        help="closed-loop and plant-only runs, alternated (default 5)",
    )
    parser.add_argument(
        "--states",
        type=positive_int,
        default=400,
        help="logged states for the naive-vs-project comparison (default 400)",
    )
    parser.add_argument(
        "--json", metavar="FILE", default=None, help="also write the figures here"
    )
    parser.add_argument(
        "--no-rss", action="store_true", help="skip the two memory subprocesses"
    )
    parser.add_argument(
        "--scale",
        action="store_true",
        help="the scale benchmark instead (ptsf_drake.tools.scale_bench; "
        "--scale --help for its options)",
    )
    parser.add_argument(
        "--velocity",
        action="store_true",
        help="the velocity filter's tick beside the torque filter's at 21 and "
        "441 rows instead (ptsf_drake.tools.velocity_tick; --velocity --help "
        "for its options)",
    )
    parser.add_argument(
        "--guard",
        action="store_true",
        help="the bus guard's tick in one process instead (GuardCore.OnStatus "
        "and the log line, torque and velocity; ptsf_drake.tools.guard_tick)",
    )
    return parser


def run_benchmark(
    scenario: Scenario | None = None,
    *,
    repeats: int = 5,
    states: int = 400,
    rss: bool = True,
) -> dict:
    """Runs every measurement; returns the figures as a dict."""
    start = time.perf_counter()
    scenario = scenario or Scenario()
    res = {"machine": machine(), "repeats": repeats, "scenario": scenario.filter}
    res["closed_loop"], log = measure_closed_loop(scenario, repeats)
    res["robust"] = measure_robust_cost(scenario, repeats)
    res["breakdown"] = measure_loop_breakdown(scenario, repeats)
    res["naive"] = measure_naive(scenario, log, states, 3)
    res["calls"] = measure_calls(scenario, log, 2000)
    res["peak_rss"] = (
        measure_peak_rss()
        if rss
        else {"build_mib": 0.0, "run_mib": 0.0, "run_minus_build_mib": 0.0}
    )
    res["self_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    res["bench_seconds"] = time.perf_counter() - start
    return res


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--scale" in argv:
        return scale_bench.main([a for a in argv if a != "--scale"])
    if "--velocity" in argv:
        return velocity_tick.main([a for a in argv if a != "--velocity"])
    if "--guard" in argv:
        return guard_tick.main([a for a in argv if a != "--guard"])
    args = _parser().parse_args(argv)
    res = run_benchmark(repeats=args.repeats, states=args.states, rss=not args.no_rss)
    print(format_report(res))
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
