"""Simulating the study's diagram, and the per-tick log of a run."""

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.multibody.plant import MultibodyPlant
from pydrake.solvers import SolverInterface
from pydrake.systems.analysis import Simulator

from ptsf_drake.baxter.diagram import MakeStudyDiagram, StudyDiagram
from ptsf_drake.baxter.model import TOOL_FRAME
from ptsf_drake.baxter.scenario import Scenario


@dataclass
class SimulationLog:
    """One run, one row per control tick, SI units.

    ``tau_nominal[k]``, ``tau_safe[k]`` and ``h[k]`` are what the filter computed
    from the state ``q[k], v[k]`` at ``t[k]``.
    """

    t: np.ndarray
    q: np.ndarray
    v: np.ndarray
    q_desired: np.ndarray
    v_desired: np.ndarray
    vdot_desired: np.ndarray
    tau_nominal: np.ndarray
    tau_safe: np.ndarray
    h: np.ndarray
    hdot: np.ndarray
    active: np.ndarray
    qp_status: np.ndarray
    delta_tau_norm: np.ndarray
    sigma_min_J: np.ndarray
    p_tool: np.ndarray
    p_tool_desired: np.ndarray
    barrier_names: list[str]
    qp_failures: int
    wall_time_s: float
    tick_durations_s: np.ndarray
    scenario: Scenario
    filter_tick_phases_s: dict[str, np.ndarray] = field(default_factory=dict)
    """Per tick, the parts of ``tick_durations_s`` (SafetyFilter.tick_phases_s)."""
    nominal_tick_durations_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    nominal_tick_phases_s: dict[str, np.ndarray] = field(default_factory=dict)
    max_violation: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per tick, the filter's ``max_violation`` (rad/s^2; 0 when solved)."""
    unreachable_rows: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per tick, violated rows no acceleration could change (b_i = 0)."""
    torque_limits_active: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Per tick, how many actuators are at the filter's torque limits."""
    disturbance_torque: np.ndarray | None = None
    """Per tick, the observer's estimate dhat (with ``scenario.robust``)."""
    command: str = "torque"
    """How the arm was commanded: ``torque`` (this module) or ``velocity``
    (``velocity_study.py``: ``tau_safe`` is then the plant's net actuation,
    ``tau_nominal`` the servo's feedforward)."""
    v_nominal: np.ndarray | None = None
    """Velocity runs, per tick: the nominal velocity v_nom (rad/s)."""
    v_safe: np.ndarray | None = None
    """Velocity runs, per tick: the filter's command v_safe (rad/s)."""
    q_command: np.ndarray | None = None
    """Velocity runs, per tick: the servo's desired position q_cmd (rad)."""
    margin: np.ndarray | None = None
    """Velocity runs, per tick and row: the sampled-data margin mu_i."""

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays written to ``log.npz``: the paper's, and with
        ``scenario.robust`` or ``scenario.torque_limits`` also
        ``max_violation``, ``unreachable_rows``, ``torque_limits_active``
        (and ``disturbance_torque`` with the observer); velocity runs add
        ``v_nominal``, ``v_safe``, ``q_command`` and ``margin``."""
        out = self._paper_arrays()
        sc = self.scenario
        if sc.robust or sc.torque_limits:
            for name in ("max_violation", "unreachable_rows", "torque_limits_active"):
                out[name] = getattr(self, name)
        if self.disturbance_torque is not None:
            out["disturbance_torque"] = self.disturbance_torque
        if self.command == "velocity":
            for name in ("v_nominal", "v_safe", "q_command", "margin"):
                out[name] = getattr(self, name)
        return out

    def _paper_arrays(self) -> dict[str, np.ndarray]:
        names = [
            "t",
            "q",
            "v",
            "q_desired",
            "v_desired",
            "vdot_desired",
            "tau_nominal",
            "tau_safe",
            "h",
            "hdot",
            "active",
            "qp_status",
            "delta_tau_norm",
            "sigma_min_J",
            "p_tool",
            "p_tool_desired",
        ]
        return {name: getattr(self, name) for name in names}


def simulate(
    scenario: Scenario | None = None,
    *,
    controller_plant: MultibodyPlant | None = None,
    meshcat=None,
    progress=None,
    study: StudyDiagram | None = None,
    solver: SolverInterface | None = None,
    realtime_rate: float = 0.0,
) -> SimulationLog:
    """Builds and runs the closed loop; returns the per-tick logs.

    Args:
        scenario: the run (default: the paper's, or ``study``'s).
        progress: optional callable ``progress(t)`` called about 100 times.
        study: a diagram already built by :func:`MakeStudyDiagram` (then
            ``controller_plant``, ``meshcat`` and ``solver`` are ignored). With
            ``scenario`` too, the run is ``scenario`` on that diagram: its
            obstacles' geometry and initial state are set in the run's
            context (:meth:`StudyDiagram.SetScenario`; anything else must
            equal the diagram's scenario).
        solver: the filter's QP solver (default DAQP).
        realtime_rate: the simulator's target real-time rate (0: as fast as
            possible; 1: real time, for watching it in Meshcat). It paces the
            run only: the log is the same.

    Raises:
        UnsafeInitialStateError: some h_i(0) <= 0 (from ``Initialize``).
        ConfigurationError: the scenario is invalid, or the filter's rate
            violates condition (13) at the initial state.
    """
    if study is None:
        study = MakeStudyDiagram(
            scenario,
            controller_plant=controller_plant,
            meshcat=meshcat,
            solver=solver,
        )
    simulator = Simulator(study.diagram)
    context = simulator.get_mutable_context()
    if scenario is None or scenario is study.scenario:
        scenario = study.scenario
        study.SetInitialState(context)
    else:
        study.SetScenario(context, scenario)
    period = scenario.control_period_s
    n_ticks = round(scenario.sim_duration_s / period)
    t_end = n_ticks * period
    simulator.set_target_realtime_rate(realtime_rate)
    wall_start = time.perf_counter()
    simulator.Initialize()
    if progress is None:
        simulator.AdvanceTo(t_end)
    else:
        for t in np.linspace(0.0, t_end, 101)[1:]:
            simulator.AdvanceTo(t)
            progress(min(t, scenario.sim_duration_s))
    wall = time.perf_counter() - wall_start
    return _collect(study, scenario, simulator, n_ticks, wall)


def collect_log(
    study: StudyDiagram, simulator: Simulator, *, wall_time_s: float = 0.0
) -> SimulationLog:
    """The log of the run so far in ``simulator`` (of ``study``'s diagram):
    ticks 0..k, with t_k = k * control period the last tick at or before its
    time. ``wall_time_s`` is recorded as the run's wall time."""
    period = study.scenario.control_period_s
    n_ticks = int(simulator.get_context().get_time() / period + 1e-9)
    return _collect(study, study.scenario, simulator, n_ticks, wall_time_s)


def tool_positions(plant: MultibodyPlant, q: np.ndarray) -> np.ndarray:
    """The tool point (``TOOL_FRAME``'s origin) at each row of ``q``, in the
    world: forward kinematics on ``plant``, shape (len(q), 3)."""
    context = plant.CreateDefaultContext()
    frame = plant.GetFrameByName(TOOL_FRAME)
    out = np.empty((len(q), 3))
    for k, qk in enumerate(q):
        plant.SetPositions(context, qk)
        out[k] = frame.CalcPoseInWorld(context).translation()
    return out


def _reference_log(study: StudyDiagram, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """q_d, v_d, vdot_d and the desired tool path at the ticks ``t``: they
    depend on the diagram alone (its reference), so they are kept with it."""
    cache = study.reference_logs
    key = (t.size, float(t[-1]))
    if key not in cache:
        if len(cache) >= 4:  # runs of other lengths: keep a few
            cache.pop(next(iter(cache)))
        refs = [study.reference.Evaluate(ti) for ti in t]
        q_d = np.array([r[0] for r in refs])
        cache[key] = (
            q_d,
            np.array([r[1] for r in refs]),
            np.array([r[2] for r in refs]),
            tool_positions(study.controller_plant, q_d),
        )
    return tuple(a.copy() for a in cache[key])


def _collect(
    study: StudyDiagram,
    scenario: Scenario,
    simulator: Simulator,
    n_ticks: int,
    wall: float,
):
    context = simulator.get_context()
    logs = {k: v.FindLog(context) for k, v in study.loggers.items()}
    t_raw = logs["state"].sample_times()
    period = scenario.control_period_s
    expected = np.arange(n_ticks + 1) * period
    if t_raw.shape != expected.shape or not np.allclose(t_raw, expected, atol=1e-9):
        raise RuntimeError(
            f"unexpected log times: {t_raw.size} samples, expected {expected.size}"
        )
    n = study.plant.num_velocities()
    # Row k of every log: the state at t_k and what the filter computed from it.
    x = logs["state"].data().T
    tau = logs["safe_torque"].data().T
    diag = logs["diagnostics"].data().T
    sl = study.safety_filter.diagnostics_slices()
    t = expected[: n_ticks + 1]
    q_d, v_d, vdot_d, p_tool_d = _reference_log(study, t)
    q = x[:, :n]
    filter_context = study.safety_filter.GetMyContextFromRoot(context)
    nominal_context = study.nominal.GetMyContextFromRoot(context)
    return SimulationLog(
        t=t,
        q=q,
        v=x[:, n:],
        q_desired=q_d,
        v_desired=v_d,
        vdot_desired=vdot_d,
        tau_nominal=diag[:, sl["nominal_torque"]],
        tau_safe=tau,
        h=diag[:, sl["h"]],
        hdot=diag[:, sl["hdot"]],
        active=diag[:, sl["active"]] > 0.5,
        qp_status=diag[:, sl["qp_status"]][:, 0].astype(int),
        delta_tau_norm=diag[:, sl["delta_tau_norm"]][:, 0],
        sigma_min_J=diag[:, sl["sigma_min_J"]][:, 0],
        p_tool=tool_positions(study.controller_plant, q),
        p_tool_desired=p_tool_d,
        barrier_names=[b.label for b in study.safety_filter.barriers],
        qp_failures=int(diag[-1, sl["qp_failures"]][0]),
        wall_time_s=wall,
        tick_durations_s=study.safety_filter.tick_durations_s(filter_context),
        scenario=scenario,
        filter_tick_phases_s=study.safety_filter.tick_phases_s(filter_context),
        nominal_tick_durations_s=study.nominal.tick_durations_s(nominal_context),
        nominal_tick_phases_s=study.nominal.tick_phases_s(nominal_context),
        max_violation=diag[:, sl["max_violation"]][:, 0],
        unreachable_rows=diag[:, sl["unreachable_rows"]][:, 0].astype(int),
        torque_limits_active=diag[:, sl["torque_limits_active"]][:, 0].astype(int),
        disturbance_torque=(
            logs["disturbance_torque"].data().T
            if "disturbance_torque" in logs
            else None
        ),
    )
