"""The study, interactive: simulated at real time in Meshcat, with buttons and sliders.

From the command line (it prints the URL to open)::

    python -m ptsf_drake.run --interactive [--duration-limit SECONDS]

or from a notebook cell::

    from ptsf_drake.baxter.interactive import run_interactive
    session = run_interactive(Scenario(), meshcat=meshcat, duration_limit_s=30)

The study's diagram, with a ``MeshcatVisualizer`` in it
(:func:`~ptsf_drake.baxter.meshcat_scene.AddStudyVisualization`: obstacles
orange while their rows bind, one h bar per obstacle), is advanced one
control period at a time by a simulator at real-time rate 1. Between two
periods the session reads Meshcat's controls (*Open Controls* in the page):

- **Restart**: t = 0, a fresh default context of the same diagram (state,
  time and logs), the sliders' obstacle values applied again;
- **Filter: PTSf**, **Filter: ESf rho=4**, **Filter: ESf rho=1.5**,
  **Filter: none**: the diagram is rebuilt with that filter and the task
  starts again at t = 0 (see *Design* below);
- **Quit**; the session also stops on Ctrl-C, on SIGTERM, after
  ``duration_limit_s`` seconds of wall time and, with ``watch_stdin`` when
  standard input is a terminal, at Enter or the end of input (standard input
  that is not a terminal, e.g. ``< /dev/null``, ``nohup`` or a notebook's
  subprocess, is not read: its end is no one's answer);
  :func:`stop_conditions` says which apply, ``InteractiveResult.ended_by``
  which one ended it;
- sliders **sphere x / y / z / radius** and **table height** (metres),
  applied through :func:`apply_obstacle_sliders` whenever one changes.

After T (``scenario.sim_duration_s``) the arm rests where the run ended and
the session waits for a button. When it stops, the current run (since the
last Restart or filter switch) is the session's result: its
:class:`~ptsf_drake.baxter.simulation.SimulationLog` (up to the last tick
simulated), its summary and its recording as a standalone page, which
:func:`run_interactive` writes as ``summary.json``, ``log.npz`` and
``replay.html``, like any run.

Design: a filter switch rebuilds the diagram rather than keeping the four
filters in one diagram and selecting an output. Four filters would solve
four QPs every period (the PTSf's tick is the most expensive part of the
loop, and the real-time budget is shared with Meshcat), and a filter
switched in mid-task would start from a state its gain schedule was not
made for (the PTSf's is timed from t = 0 to T). Restarting at t = 0 makes
every run of the session a whole run of one method: its log is the same as
the one ``python -m ptsf_drake.run --filter ... --fast`` writes
(tests/test_interactive.py).
"""

import copy
import dataclasses
import math
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator

from ptsf_drake.baxter.diagram import MakeStudyDiagram, StudyDiagram
from ptsf_drake.baxter.meshcat_scene import StudyVisualization
from ptsf_drake.baxter.metrics import (
    ObstacleDistances,
    obstacle_distances,
    summarize,
)
from ptsf_drake.baxter.outputs import save_run
from ptsf_drake.baxter.scenario import Scenario, method_label
from ptsf_drake.baxter.simulation import SimulationLog, collect_log
from ptsf_drake.cli import on_sigterm, stdin_is_terminal
from ptsf_drake.errors import ConfigurationError

RESTART = "Restart"
QUIT = "Quit"
FILTER_CHOICES: dict[str, dict] = {
    "PTSf": {"filter": "ptsf"},
    "ESf rho=4": {"filter": "esf", "rho": 4.0},
    "ESf rho=1.5": {"filter": "esf", "rho": 1.5},
    "none": {"filter": "none"},
}
"""The filter buttons (``Filter: <key>``) and the scenario changes they make."""

SPHERE_X, SPHERE_Y, SPHERE_Z = "sphere x (m)", "sphere y (m)", "sphere z (m)"
SPHERE_RADIUS = "sphere radius (m)"
TABLE_HEIGHT = "table height (m)"
SLIDER_STEP_M = 0.005
_SLIDER_RANGES = {
    SPHERE_X: (0.3, 1.1),
    SPHERE_Y: (-1.0, 0.2),
    SPHERE_Z: (-0.2, 0.6),
    SPHERE_RADIUS: (0.05, 0.3),
    TABLE_HEIGHT: (-0.3, 0.1),
}
_IDLE_POLL_S = 0.02
"""How often the controls are read while the task is over (wall seconds)."""

# What ended a session (``InteractiveResult.ended_by``).
ENDED_BY_QUIT = "Quit"
ENDED_BY_CTRL_C = "Ctrl-C"
ENDED_BY_SIGTERM = "SIGTERM"
ENDED_BY_DURATION_LIMIT = "duration limit"
ENDED_BY_STDIN = "Enter or end of input"


def filter_button(choice: str) -> str:
    """The name of the button that switches to ``choice`` (``Filter: PTSf``)."""
    return f"Filter: {choice}"


@dataclass
class InteractiveStudy:
    """The diagram of one filter choice and its Meshcat scene."""

    study: StudyDiagram
    visualization: StudyVisualization


def MakeInteractiveStudy(
    scenario: Scenario, meshcat: Meshcat, *, default_view: bool = True
) -> InteractiveStudy:
    """The study's diagram (``MakeStudyDiagram``, with Meshcat) and its scene.

    ``default_view`` False keeps the viewer's camera (a filter switch).
    """
    meshcat.Delete("/ptsf")
    study = MakeStudyDiagram(scenario, meshcat=meshcat, default_view=default_view)
    return InteractiveStudy(study=study, visualization=study.visualization)


def obstacle_slider_defaults(scenario: Scenario) -> dict[str, float]:
    """The sliders the scenario has obstacles for, at its values: the first
    sphere's centre and radius, the first plane's offset (its height, for a
    horizontal table)."""
    values = {}
    if scenario.spheres:
        sphere = scenario.spheres[0]
        values |= dict(
            zip((SPHERE_X, SPHERE_Y, SPHERE_Z), sphere.center_m, strict=True)
        )
        values[SPHERE_RADIUS] = sphere.radius_m
    if scenario.planes:
        values[TABLE_HEIGHT] = scenario.planes[0].offset_m
    return {k: float(v) for k, v in values.items()}


def scenario_with_sliders(scenario: Scenario, values: Mapping[str, float]) -> Scenario:
    """``scenario`` with its first sphere and its first plane where the
    sliders' ``values`` put them (the inverse of :func:`obstacle_slider_defaults`)."""
    changes = {}
    if SPHERE_X in values and scenario.spheres:
        sphere = dataclasses.replace(
            scenario.spheres[0],
            center_m=[values[SPHERE_X], values[SPHERE_Y], values[SPHERE_Z]],
            radius_m=values[SPHERE_RADIUS],
        )
        changes["spheres"] = [sphere, *scenario.spheres[1:]]
    if TABLE_HEIGHT in values and scenario.planes:
        plane = dataclasses.replace(scenario.planes[0], offset_m=values[TABLE_HEIGHT])
        changes["planes"] = [plane, *scenario.planes[1:]]
    return scenario.replace(**changes)


def distances_over_history(
    log: SimulationLog, history: Sequence[tuple[float, Mapping[str, float]]]
) -> ObstacleDistances:
    """The tool's obstacle distances at each tick of ``log`` against the
    obstacles where the sliders had them then: ``history`` lists ``(t,
    slider values)`` from t = 0 on, each in force from its time on."""
    starts = np.array([t for t, _ in history])
    segment = np.searchsorted(starts, log.t, side="right") - 1
    out = None
    for i, (_, values) in enumerate(history):
        view = copy.copy(log)
        view.scenario = scenario_with_sliders(log.scenario, values)
        part = obstacle_distances(view)
        if out is None:
            out = part
            continue
        ticks = segment == i
        out.spheres[ticks] = part.spheres[ticks]
        out.planes[ticks] = part.planes[ticks]
        out.nearest[ticks] = part.nearest[ticks]
    return out


def apply_obstacle_sliders(
    study: InteractiveStudy, context, values: Mapping[str, float]
) -> None:
    """Applies the obstacle sliders' ``values`` to ``study`` at ``context``
    (the simulator's mutable root context): the one place the sliders act.

    The first sphere (``sphere0``: centre and radius) and the first plane
    (``plane0``: its offset, the table's height) are set as the filter's
    obstacle parameters in its context
    (:meth:`~ptsf_drake.safety_filter.SafetyFilter.SetObstacleParameters`),
    so the rows of the next tick guard them where the sliders put them (no
    rebuild, no restart), and they are drawn there (recorded at the
    context's time). With no filter (``none``) only the drawing moves.
    """
    scene = study.visualization.scene
    safety_filter = study.study.safety_filter
    guarded = safety_filter.obstacle_names()
    filter_context = safety_filter.GetMyMutableContextFromRoot(context)
    t = context.get_time()
    if SPHERE_X in values and "sphere0" in scene.shapes:
        center = [values[SPHERE_X], values[SPHERE_Y], values[SPHERE_Z]]
        radius = values[SPHERE_RADIUS]
        if "sphere0" in guarded:
            safety_filter.SetObstacleParameters(
                filter_context, "sphere0", center_m=center, radius_m=radius
            )
        scene.MoveSphere("sphere0", center, radius, t)
    if TABLE_HEIGHT in values and "plane0" in scene.shapes:
        if "plane0" in guarded:
            safety_filter.SetObstacleParameters(
                filter_context, "plane0", offset_m=values[TABLE_HEIGHT]
            )
        scene.MovePlane("plane0", values[TABLE_HEIGHT], t)


@dataclass
class InteractiveResult:
    """The session's current run when it stopped."""

    log: SimulationLog
    summary: dict
    replay_html: str
    realtime_rate: float
    """Achieved over the run: simulated time / wall time from its t = 0 to its
    last tick (a run that was waiting at its end counts until its end only)."""
    choice: str
    """The filter of the run (a :data:`FILTER_CHOICES` key, or the scenario's
    own method label)."""
    restarts: int = 0
    """How many runs the session started after its first."""
    output_dir: Path | None = None
    events: list[str] = field(default_factory=list)
    """The controls acted on, in order (``Restart``, ``Filter: none``, ...)."""
    ended_by: str = ""
    """What ended the session: one of the ``ENDED_BY_*`` values."""


def stop_conditions(duration_limit_s: float | None, *, watch_stdin: bool) -> str:
    """What ends a session run with these options, as a sentence: standard
    input counts only when ``watch_stdin`` and it is a terminal."""
    ends = ["Quit in Meshcat's controls", "Ctrl-C", "SIGTERM"]
    if duration_limit_s is not None:
        ends.append(f"{duration_limit_s:g} s of wall time (--duration-limit)")
    if watch_stdin and stdin_is_terminal():
        ends.append("Enter or end of input here")
    text = "the session ends at " + ", ".join(ends[:-1]) + " or " + ends[-1]
    if watch_stdin and not stdin_is_terminal():
        text += " (standard input is not a terminal: not read)"
    return text


def _choice_of(scenario: Scenario) -> str:
    for choice, changes in FILTER_CHOICES.items():
        if all(getattr(scenario, k) == v for k, v in changes.items()):
            return choice
    return method_label(scenario.filter, rho=scenario.rho, c=scenario.c)


class InteractiveSession:
    """An interactive run of the study on ``meshcat``; see the module's text.

    Args:
        scenario: the first run (its filter is the first choice).
        meshcat: where to show it and read the controls; the session adds its
            buttons and sliders and removes them in :meth:`Close`.
        realtime_rate: the simulator's target rate (1: real time).
    """

    def __init__(
        self, scenario: Scenario, *, meshcat: Meshcat, realtime_rate: float = 1.0
    ):
        if not (math.isfinite(realtime_rate) and realtime_rate > 0):
            raise ConfigurationError(
                f"realtime_rate={realtime_rate!r} must be finite and > 0"
            )
        self.meshcat = meshcat
        self.realtime_rate = realtime_rate
        self.base = scenario.validate()
        self.choice = _choice_of(self.base)
        self.events: list[str] = []
        self.restarts = 0
        self._buttons = [RESTART, *map(filter_button, FILTER_CHOICES), QUIT]
        for name in self._buttons:
            meshcat.AddButton(name)
        self._clicks = dict.fromkeys(self._buttons, 0)
        # Applied: the scenario's own values until a slider moves (a slider
        # rounds to its step); read: what the sliders showed at the last poll.
        self._sliders = obstacle_slider_defaults(self.base)
        self._slider_read = {
            name: meshcat.AddSlider(
                name,
                min(_SLIDER_RANGES[name][0], value),
                max(_SLIDER_RANGES[name][1], value),
                SLIDER_STEP_M,
                value,
            )
            for name, value in self._sliders.items()
        }
        self.interactive = MakeInteractiveStudy(self.base, meshcat)
        self.simulator = Simulator(self.interactive.study.diagram)
        self._Start()

    # ---- the current run ----------------------------------------------------

    @property
    def study(self) -> StudyDiagram:
        return self.interactive.study

    @property
    def scenario(self) -> Scenario:
        return self.study.scenario

    @property
    def context(self):
        return self.simulator.get_context()

    @property
    def running(self) -> bool:
        """False once the run reached ``scenario.sim_duration_s``."""
        return self._tick < self._num_ticks

    def _Start(self) -> None:
        """t = 0 in a fresh default context; recording from there."""
        study, simulator = self.study, self.simulator
        simulator.reset_context(study.diagram.CreateDefaultContext())
        context = simulator.get_mutable_context()
        study.SetInitialState(context)
        apply_obstacle_sliders(self.interactive, context, self._sliders)
        self.meshcat.DeleteRecording()
        self.interactive.visualization.StartRecording()
        simulator.set_target_realtime_rate(self.realtime_rate)
        self._tick = 0
        self._num_ticks = round(
            self.scenario.sim_duration_s / self.scenario.control_period_s
        )
        self._wall_start = time.perf_counter()
        try:
            simulator.Initialize()
        except ConfigurationError as e:  # the sliders put an obstacle on the arm
            self._RefuseSliders(e)
            apply_obstacle_sliders(self.interactive, context, self._sliders)
            simulator.Initialize()
        self._wall_simulating = time.perf_counter() - self._wall_start
        # Where the sliders had the obstacles, from t = 0 (for the summary).
        self.obstacle_history = [(0.0, dict(self._sliders))]

    def _RefuseSliders(self, error: ConfigurationError) -> None:
        """An unsafe start from the sliders' obstacles: they go back to the
        scenario's values (in the page too), and the session goes on."""
        message = " ".join(str(error).split())
        self.events.append(f"refused: {message}")
        print(
            f"the obstacles as the sliders set them make the start unsafe "
            f"({message}); they go back to the scenario's",
            file=sys.stderr,
        )
        self._sliders = obstacle_slider_defaults(self.scenario)
        for name, value in self._sliders.items():
            self.meshcat.SetSliderValue(name, value)
        self._slider_read = {
            name: self.meshcat.GetSliderValue(name) for name in self._sliders
        }

    def Restart(self) -> None:
        """The same filter from t = 0."""
        self.restarts += 1
        self._Start()

    def SwitchFilter(self, choice: str) -> None:
        """Rebuilds the diagram with ``choice`` (a :data:`FILTER_CHOICES` key)
        and starts it at t = 0."""
        if choice not in FILTER_CHOICES:
            raise ConfigurationError(
                f"choice={choice!r} is not a filter; allowed: "
                f"{', '.join(FILTER_CHOICES)}"
            )
        scenario = self.base.replace(**FILTER_CHOICES[choice]).validate()
        self.interactive = MakeInteractiveStudy(
            scenario, self.meshcat, default_view=False
        )
        self.simulator = Simulator(self.interactive.study.diagram)
        self.choice = choice
        self.restarts += 1
        self._Start()

    def Advance(self) -> None:
        """Simulates one control period (paced at the real-time rate)."""
        if not self.running:
            return
        self._tick += 1
        self.simulator.AdvanceTo(self._tick * self.scenario.control_period_s)
        # Wall time from t = 0 to this tick, the reading of the controls included.
        self._wall_simulating = time.perf_counter() - self._wall_start

    # ---- the controls -----------------------------------------------------

    def PollControls(self) -> bool:
        """Acts on every button clicked and slider moved since the last poll;
        returns True when Quit was clicked."""
        clicked = []
        for name in self._buttons:
            count = self.meshcat.GetButtonClicks(name)
            if count > self._clicks[name]:
                clicked.append(name)
            self._clicks[name] = count
        for name in clicked:
            self.events.append(name)
            if name == QUIT:
                return True
            if name == RESTART:
                self.Restart()
            else:
                self.SwitchFilter(name.removeprefix("Filter: "))
        values = {name: self.meshcat.GetSliderValue(name) for name in self._sliders}
        if values != self._slider_read:
            self._slider_read = values
            self._sliders = dict(values)
            context = self.simulator.get_mutable_context()
            apply_obstacle_sliders(self.interactive, context, values)
            self.obstacle_history.append((context.get_time(), dict(values)))
        return False

    def slider_values(self) -> dict[str, float]:
        """The obstacle sliders' values as last applied."""
        return dict(self._sliders)

    # ---- serving ----------------------------------------------------------

    def Run(
        self, duration_limit_s: float | None = None, *, watch_stdin: bool = False
    ) -> InteractiveResult:
        """Serves until Quit, Ctrl-C, SIGTERM, ``duration_limit_s`` wall
        seconds or, with ``watch_stdin`` when standard input is a terminal, a
        line or the end of input (:func:`stop_conditions`); then
        :meth:`Finish`, whose ``ended_by`` says which. SIGTERM is handled
        only when called from the main thread."""
        if duration_limit_s is not None and not (
            math.isfinite(duration_limit_s) and duration_limit_s >= 0
        ):
            raise ConfigurationError(
                f"duration_limit_s={duration_limit_s!r} must be finite and >= 0"
            )
        ended: list[str] = []  # the first is what ended it

        def end(reason: str) -> None:
            ended.append(reason)

        if watch_stdin and stdin_is_terminal():
            threading.Thread(
                target=lambda: (sys.stdin.readline(), end(ENDED_BY_STDIN)),
                daemon=True,
            ).start()
        wall_start = time.monotonic()
        with on_sigterm(lambda: end(ENDED_BY_SIGTERM)):
            try:
                while not ended:
                    if duration_limit_s is not None and (
                        time.monotonic() - wall_start >= duration_limit_s
                    ):
                        end(ENDED_BY_DURATION_LIMIT)
                    elif self.PollControls():
                        end(ENDED_BY_QUIT)
                    elif self.running:
                        self.Advance()
                    else:
                        time.sleep(_IDLE_POLL_S)
            except KeyboardInterrupt:
                end(ENDED_BY_CTRL_C)
            result = self.Finish()
        result.ended_by = ended[0]
        return result

    def _Summary(self, log: SimulationLog) -> dict:
        """``summarize(log)``, its distances against the obstacles where the
        sliders had them at each tick, and that history."""
        # A change at or after the last logged tick (the run over) moved nothing.
        first, *changes = self.obstacle_history
        history = [first, *((t, v) for t, v in changes if t < log.t[-1])]
        summary = summarize(log, distances=distances_over_history(log, history))
        summary["obstacle_history"] = [{"t_s": t, **v} for t, v in history]
        return summary

    def Finish(self) -> InteractiveResult:
        """The current run's log, summary and replay (the recording is
        published to the viewer too)."""
        visualization = self.interactive.visualization
        log = collect_log(self.study, self.simulator, wall_time_s=self._wall_simulating)
        t_end = float(log.t[-1])
        if t_end < self.scenario.sim_duration_s:
            log.scenario = self.scenario.replace(sim_duration_s=max(t_end, 0.0))
        visualization.visualizer.StopRecording()
        visualization.scene.SetActualPath(log.t, log.p_tool, recording=True)
        animation = visualization.visualizer.get_mutable_recording()
        animation.set_autoplay(True)
        animation.set_clamp_when_finished(True)
        visualization.visualizer.PublishRecording()
        rate = t_end / self._wall_simulating if self._wall_simulating > 0 else math.nan
        return InteractiveResult(
            log=log,
            summary=self._Summary(log),
            replay_html=self.meshcat.StaticHtml(),
            realtime_rate=rate,
            choice=self.choice,
            restarts=self.restarts,
            events=list(self.events),
        )

    def Close(self) -> None:
        """Removes the session's buttons and sliders from the Meshcat."""
        for name in self._buttons:
            self.meshcat.DeleteButton(name, strict=False)
        for name in self._sliders:
            self.meshcat.DeleteSlider(name, strict=False)


def run_interactive(
    scenario: Scenario | None = None,
    *,
    meshcat: Meshcat,
    duration_limit_s: float | None = None,
    output_dir: str | Path | None = None,
    overwrite: bool = False,
    watch_stdin: bool = False,
    realtime_rate: float = 1.0,
) -> InteractiveResult:
    """Runs an interactive session of ``scenario`` (default: the paper's) on
    ``meshcat`` until Quit, Ctrl-C, SIGTERM, ``duration_limit_s`` wall
    seconds or, with ``watch_stdin`` when standard input is a terminal, the
    end of a line or of input (:func:`stop_conditions`).

    Args:
        scenario: the first run; the buttons switch its filter.
        meshcat: where to show it (``StartMeshcat()`` in a notebook); the
            session's controls are removed when it stops.
        duration_limit_s: stop by itself after this long (None: never).
        output_dir: if given, write the current run there as
            ``summary.json``, ``log.npz`` and ``replay.html``.
        overwrite: replace ``output_dir``'s files.
        watch_stdin: stop at Enter or end of input when standard input is a
            terminal (the command line); otherwise it is not read.
        realtime_rate: the simulator's target rate (1: real time).

    Returns:
        the run the session ended with (:class:`InteractiveResult`).
    """
    session = InteractiveSession(
        scenario or Scenario(), meshcat=meshcat, realtime_rate=realtime_rate
    )
    try:
        result = session.Run(duration_limit_s, watch_stdin=watch_stdin)
    finally:
        session.Close()
    if output_dir is not None:
        output_dir = Path(output_dir)
        with on_sigterm(lambda: None):  # a second SIGTERM does not cut the files
            save_run(
                output_dir, result.log, result.summary, overwrite, result.replay_html
            )
        result.output_dir = output_dir
    return result
