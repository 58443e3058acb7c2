"""Runs the paper's Baxter study: the PTSf, the ESf or the nominal controller.

Simulates Baxter's right arm following the 6-s parabolic task past a sphere
and down onto a table, prints a summary table and writes into the output
directory:

  summary.json  the figures of merit and the whole scenario as run
  log.npz       per-tick arrays (t, q, v, q_desired, v_desired, tau_nominal,
                tau_safe, h, p_tool, ...), SI units
  replay.html   the run in Meshcat, one standalone file: open it in a browser
                (no server, no Python needed)

With --meshcat, the run is simulated live, at real time, in a Meshcat served
on this machine (the URL is printed) and recorded as it goes; the achieved
real-time rate is printed, and Meshcat keeps serving until Ctrl-C, SIGTERM,
Enter or end of input (read only when standard input is a terminal) or
--duration-limit seconds.
With --meshcat --fast it is simulated as fast as possible first and then
replayed in Meshcat. --compare --meshcat replays the four runs side by side.

With --interactive, Meshcat's controls restart the task, switch the filter
(PTSf, ESf rho = 4, ESf rho = 1.5, none) and quit, and sliders set the
sphere and the table; it serves until Quit, Ctrl-C, SIGTERM,
--duration-limit seconds, or Enter or end of input when standard input is a
terminal (under nohup, < /dev/null or a notebook's subprocess it is not
read), then writes the last run. Which of these apply is printed at start.

Examples:

  python -m ptsf_drake.run --filter ptsf
  python -m ptsf_drake.run --filter esf --rho 1.5
  python -m ptsf_drake.run --filter ptsf --sphere-dz -0.12
  python -m ptsf_drake.run --scenario my_scenario.yaml --output-dir out/mine
  python -m ptsf_drake.run --filter ptsf --meshcat
  python -m ptsf_drake.run --compare --meshcat   # the four runs side by side
  python -m ptsf_drake.run --interactive
  python -m ptsf_drake.run --compare            # Figs. 3-9 and the table
  python -m ptsf_drake.run --compare --mu2-blend 0   # with the paper's hard clip
  python -m ptsf_drake.run --height-study       # Fig. 10
  python -m ptsf_drake.run --sim-duration 7        # continue 1 s past T
  python -m ptsf_drake.run --velocity-noise 0.02 --noise-seed 3
  python -m ptsf_drake.run --payload-kg 0.1      # a payload the model lacks
  python -m ptsf_drake.run --controller-damping-scale 0.9
  ptsf-drake --torque-saturation --payload-kg 1.5 --controller-payload-kg 1.5
  python -m ptsf_drake.run --robust --payload-kg 0.3   # a real arm's configuration
  python -m ptsf_drake.run --friction-nm 0.5        # unmodelled joint friction
  python -m ptsf_drake.run --experiment --filter esf --rho 1.5
  python -m ptsf_drake.run --filter ptsf --command velocity   # a velocity-commanded arm

--robust turns on what the project recommends for a real arm
(docs/robustness.md): a disturbance observer (a generalized-momentum observer
with the per-joint gains of the scenario's observer_gains_per_s) whose
estimate the nominal controller and the filter compensate, the filter's
margin robust_margin_rad_s2 for the estimate's error, and the actuators'
50/15 N m torque limits as rows of the filter's QP (--torque-limits). Off by
default: the paper's runs are unchanged. --experiment is the paper's
experiment as simulated here: unmodelled friction of 0.5 N m on every joint
and velocity noise of 0.02 rad/s (other options still apply).

--command velocity runs the task on a velocity-commanded arm
(ptsf_drake/baxter/velocity_study.py): a velocity nominal (the reference's
velocity and a prescribed-time tracking term), the VelocitySafetyFilter on
the same sphere and table, and the plant's own PD servo following the
integrated command. It writes the same files (summary.json with "command":
"velocity"); with --compare, the four runs, the table and Figs. 3-9 of the
velocity-commanded arm. --meshcat, --interactive, --height-study, --robust
and --torque-limits are for the torque-commanded arm (the default).

Bad input (an invalid value, scenario file or output directory) ends the
program with exit status 2 and a one-line message.
"""

import argparse
import sys
import threading
import time
from pathlib import Path

from ptsf_drake.baxter import compare, height_study
from ptsf_drake.baxter.interactive import run_interactive, stop_conditions
from ptsf_drake.baxter.live import simulate_live
from ptsf_drake.baxter.metrics import summarize
from ptsf_drake.baxter.outputs import (
    check_output_dir,
    default_output_dir,
    format_summary,
    run_one,
    save_run,
    simulate_with_progress,
    stamped_dir,
)
from ptsf_drake.baxter.robustness import (
    EXPERIMENT_FRICTION_NM,
    EXPERIMENT_NOISE_RAD_S,
    experiment_changes,
)
from ptsf_drake.baxter.scenario import FILTERS, Scenario, load_scenario
from ptsf_drake.baxter.velocity_study import (
    COMMANDS,
    check_velocity_scenario,
    simulate_velocity,
    summarize_velocity,
)
from ptsf_drake.baxter.visualization import (
    MakeLocalMeshcat,
    RecordComparison,
    RecordReplay,
)
from ptsf_drake.cli import (
    exit_on_error,
    finite_float,
    make_parser,
    on_sigterm,
    stdin_is_terminal,
)
from ptsf_drake.errors import PtsfError

_DEFAULTS = Scenario()


def _parser() -> argparse.ArgumentParser:
    parser = make_parser("python -m ptsf_drake.run", __doc__)
    parser.add_argument(
        "--filter",
        choices=FILTERS,
        default=None,
        help=f"safety filter (default: the scenario's, {_DEFAULTS.filter})",
    )
    parser.add_argument(
        "--command",
        choices=COMMANDS,
        default="torque",
        help="how the arm is commanded: joint torques (the paper's study, the "
        "default) or joint velocities followed by the arm's PD servo "
        "(ptsf_drake/baxter/velocity_study.py)",
    )
    parser.add_argument(
        "--rho",
        type=finite_float,
        default=None,
        help=f"ESf gain rho, eq. 58 (default {_DEFAULTS.rho})",
    )
    parser.add_argument(
        "--c",
        type=finite_float,
        default=None,
        help=f"PTSf gain c, eq. 12 (default {_DEFAULTS.c})",
    )
    parser.add_argument(
        "--mu2-max",
        type=finite_float,
        default=None,
        help=f"saturation of mu2 (default {_DEFAULTS.mu2_max})",
    )
    parser.add_argument(
        "--mu2-blend",
        type=finite_float,
        default=None,
        metavar="WIDTH",
        help="width of the C1 blend of mu2 into its saturation (default "
        f"{_DEFAULTS.mu2_blend}: from mu2 = 5 at 3.32 s to 7.5 at 3.81 s); 0 is "
        "the paper's hard clip at 3.6 s, where k0 jumps (also with --compare)",
    )
    parser.add_argument(
        "--sphere-dz",
        type=finite_float,
        default=0.0,
        metavar="METRES",
        help="shift every sphere's centre vertically (Fig. 10: -0.12, -0.067)",
    )
    parser.add_argument(
        "--duration",
        type=finite_float,
        default=None,
        metavar="SECONDS",
        help=f"task duration T (default {_DEFAULTS.duration_s}); also the "
        "simulated time unless --sim-duration is given",
    )
    parser.add_argument(
        "--sim-duration",
        type=finite_float,
        default=None,
        metavar="SECONDS",
        help=f"simulated time, may exceed T (default {_DEFAULTS.sim_duration_s})",
    )
    parser.add_argument(
        "--velocity-noise",
        type=finite_float,
        default=None,
        metavar="RAD_S",
        help="std of Gaussian noise on the measured joint velocities "
        f"(default {_DEFAULTS.velocity_noise_std_rad_s})",
    )
    parser.add_argument(
        "--noise-seed",
        type=int,
        default=None,
        metavar="N",
        help=f"seed of the velocity noise (default {_DEFAULTS.noise_seed})",
    )
    parser.add_argument(
        "--controller-damping-scale",
        type=finite_float,
        default=None,
        metavar="X",
        help="model mismatch: the controller's joint damping is X times the "
        f"plant's (default {_DEFAULTS.controller_damping_scale})",
    )
    parser.add_argument(
        "--payload-kg",
        type=finite_float,
        default=None,
        metavar="KG",
        help="a mass carried at the tool of the simulated arm "
        f"(default {_DEFAULTS.payload_kg})",
    )
    parser.add_argument(
        "--controller-payload-kg",
        type=finite_float,
        default=None,
        metavar="KG",
        help="the payload in the controller's model; model mismatch when it "
        f"differs from --payload-kg (default {_DEFAULTS.controller_payload_kg})",
    )
    parser.add_argument(
        "--torque-saturation",
        action="store_true",
        default=None,
        help="clamp the plant's torques at the 50/15 N m limits",
    )
    parser.add_argument(
        "--robust",
        action="store_true",
        default=None,
        help="the recommended configuration for a real arm: disturbance "
        "observer compensated by the controller and the filter, the filter's "
        "margin for its error, and the 50/15 N m torque limits in the QP "
        "(docs/robustness.md)",
    )
    parser.add_argument(
        "--torque-limits",
        action="store_true",
        default=None,
        help="the filter knows the 50/15 N m torque limits and keeps its "
        "torque within them (rows of its QP)",
    )
    parser.add_argument(
        "--friction-nm",
        type=finite_float,
        default=None,
        metavar="NM",
        help="unmodelled Coulomb friction on every joint of the simulated arm, "
        "smoothed below a velocity scale (docs/robustness.md; per joint in "
        "YAML: friction_nm)",
    )
    parser.add_argument(
        "--experiment",
        action="store_true",
        help="the paper's experiment as simulated here: friction of "
        f"{EXPERIMENT_FRICTION_NM} N m on every joint and velocity noise of "
        f"{EXPERIMENT_NOISE_RAD_S} rad/s unless given",
    )
    parser.add_argument(
        "--scenario",
        type=Path,
        default=None,
        metavar="FILE.yaml",
        help="scenario file (default: the paper's scenario)",
    )
    parser.add_argument(
        "--output-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="where to write (default: a new directory under out/)",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="replace the output directory if it exists",
    )
    parser.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar",
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="run the PTSf, the ESf with rho = 4 and 1.5 and the nominal "
        "controller alone; write Figs. 3-9 and a comparison table",
    )
    parser.add_argument(
        "--height-study",
        action="store_true",
        help="the PTSf with the sphere lowered from 0 to -0.15 m (Fig. 10; "
        "ptsf_drake/height_study.py)",
    )
    parser.add_argument(
        "--dz-step",
        type=finite_float,
        default=0.005,
        metavar="METRES",
        help="with --height-study: step of the sphere shift (default 0.005)",
    )
    parser.add_argument(
        "--meshcat",
        action="store_true",
        help="simulate the run live, at real time, in Meshcat (prints the URL; "
        "then serves until Ctrl-C, SIGTERM, --duration-limit or, on a terminal, "
        "Enter); with --compare: the runs side by side",
    )
    parser.add_argument(
        "--fast",
        action="store_true",
        help="with --meshcat: simulate as fast as possible, then replay it",
    )
    parser.add_argument(
        "--interactive",
        action="store_true",
        help="simulate at real time in Meshcat with buttons (Restart, the "
        "filter, Quit) and obstacle sliders, until Quit, Ctrl-C, SIGTERM, "
        "--duration-limit or, on a terminal, Enter",
    )
    parser.add_argument(
        "--duration-limit",
        type=finite_float,
        default=None,
        metavar="SECONDS",
        help="with --interactive: stop by itself after SECONDS of wall time; "
        "with --meshcat: stop serving SECONDS after the run",
    )
    return parser


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario file (or the default) with the command-line changes."""
    scenario = load_scenario(args.scenario) if args.scenario else Scenario()
    changes = {}
    if args.filter is not None:
        changes["filter"] = args.filter
    if args.rho is not None:
        changes["rho"] = args.rho
    if args.c is not None:
        changes["c"] = args.c
    if args.mu2_max is not None:
        changes["mu2_max"] = args.mu2_max
    if args.mu2_blend is not None:
        changes["mu2_blend"] = args.mu2_blend
    if args.duration is not None:
        changes["duration_s"] = changes["sim_duration_s"] = args.duration
    options = {
        "sim_duration": "sim_duration_s",
        "velocity_noise": "velocity_noise_std_rad_s",
        "noise_seed": "noise_seed",
        "controller_damping_scale": "controller_damping_scale",
        "payload_kg": "payload_kg",
        "controller_payload_kg": "controller_payload_kg",
        "torque_saturation": "torque_saturation",
        "robust": "robust",
        "torque_limits": "torque_limits",
    }
    if args.experiment:
        changes.update(experiment_changes())
    for option, name in options.items():
        if getattr(args, option) is not None:
            changes[name] = getattr(args, option)
    if args.friction_nm is not None:
        changes["friction_nm"] = [args.friction_nm] * 7
    scenario = scenario.replace(**changes)
    for sphere in scenario.spheres:
        sphere.center_m[2] += args.sphere_dz
    return scenario.validate()


def _start_meshcat():
    try:
        meshcat = MakeLocalMeshcat(port=None)
    except RuntimeError as e:
        raise PtsfError(f"--meshcat: could not start Meshcat: {e}") from None
    print(
        f"Meshcat is serving at {meshcat.web_url()} (open it in a browser)", flush=True
    )
    return meshcat


def _play_live(meshcat, log) -> str:
    """Plays the run in real time on ``meshcat``; returns the replay's HTML."""
    print(f"  playing the run in Meshcat at {meshcat.web_url()}", flush=True)
    RecordReplay(log, meshcat, realtime_rate=1.0)
    return meshcat.StaticHtml()


def _simulate_live(meshcat, scenario):
    """Simulates the run live on ``meshcat``; returns (log, replay HTML)."""
    print(
        f"  simulating {scenario.sim_duration_s:g} s live, at real time, in "
        f"Meshcat at {meshcat.web_url()}",
        flush=True,
    )
    run = simulate_live(scenario, meshcat)
    print(
        f"  achieved real-time rate {run.realtime_rate:.3f} "
        f"({run.log.t[-1]:.2f} s simulated in {run.log.wall_time_s:.2f} s)",
        flush=True,
    )
    return run.log, run.replay_html


class _TerminatedError(Exception):
    """SIGTERM while serving."""


def _raise_terminated():
    raise _TerminatedError


def _serve(meshcat, duration_limit_s: float | None = None) -> str:
    """Keeps Meshcat serving until Ctrl-C, SIGTERM, ``duration_limit_s`` or,
    when standard input is a terminal, Enter or end of input (never at the end
    of a ``/dev/null``); returns what ended it."""
    terminal = stdin_is_terminal()
    ends = ["Ctrl-C", "SIGTERM"]
    if duration_limit_s is not None:
        ends.append(f"{duration_limit_s:g} s (--duration-limit)")
    if terminal:
        ends.append("Enter")
    note = "" if terminal else " (standard input is not a terminal: not read)"
    print(
        f"  Meshcat keeps serving at {meshcat.web_url()} (the run replays from its "
        f"Animations controls) until {', '.join(ends[:-1])} or {ends[-1]}{note}",
        flush=True,
    )
    line = threading.Event()
    if terminal:
        threading.Thread(
            target=lambda: (sys.stdin.readline(), line.set()), daemon=True
        ).start()
    deadline = None if duration_limit_s is None else time.monotonic() + duration_limit_s
    ended = "duration limit"
    with on_sigterm(_raise_terminated):
        try:
            while deadline is None or time.monotonic() < deadline:
                if line.wait(0.05):  # short waits: the signal handlers run
                    ended = "Enter or end of input"
                    break
        except KeyboardInterrupt:
            ended = "Ctrl-C"
        except _TerminatedError:
            ended = "SIGTERM"
    print(f"  stopped serving: {ended}", flush=True)
    return ended


def _main_compare(parser, args) -> int:
    """``--compare``: the PTSf, both ESf and the nominal alone, Figs. 3-9."""
    with exit_on_error(parser):
        if args.filter is not None or args.rho is not None:
            raise PtsfError(
                "--compare runs the PTSf and the ESf with rho = 4 and 1.5; "
                "do not combine it with --filter or --rho"
            )
        if args.height_study:
            raise PtsfError("--compare and --height-study are separate runs")
        base = scenario_from_args(args)
        if args.command == "velocity" and args.meshcat:
            raise PtsfError("--compare --command velocity: --meshcat is for torque")
        out = args.output_dir or stamped_dir(
            "compare" if args.command == "torque" else "compare-velocity"
        )
        check_output_dir(out, args.overwrite)
        meshcat = _start_meshcat() if args.meshcat else None
        runs = compare.run_methods(
            base, compare.ALL_METHODS, quiet=args.quiet, command=args.command
        )
        table = compare.save_comparison(out, runs, args.overwrite)
    print(table, end="")
    print(f"  wrote {out}/table.md, table.csv, figures/, runs/ and replay.html")
    if meshcat is not None:
        print(f"  playing the runs side by side in Meshcat at {meshcat.web_url()}")
        logs = {r.method.label: r.log for r in runs.values()}
        RecordComparison(logs, meshcat, realtime_rate=1.0)
        _serve(meshcat, args.duration_limit)
    return 0


def _main_height_study(parser, args) -> int:
    """``--height-study``: the PTSf with the sphere lowered step by step, Fig. 10."""
    with exit_on_error(parser):
        if args.sphere_dz != 0.0:
            raise PtsfError(
                f"--height-study sweeps the sphere's height itself; "
                f"--sphere-dz={args.sphere_dz!r} is not allowed with it"
            )
        base = scenario_from_args(args)
        values = height_study.sweep_values(args.dz_step)
        out = args.output_dir or stamped_dir("height-study")
        check_output_dir(out, args.overwrite)
        rows, logs = height_study.run_height_study(base, values, quiet=args.quiet)
        table = height_study.save_height_study(out, rows, logs, args.overwrite)
    print(table, end="")
    print(f"  wrote {out}/height_study.md, .csv, figures/ and runs/")
    return 0


def _main_interactive(parser, args) -> int:
    """``--interactive``: real time in Meshcat, with buttons and sliders."""
    with exit_on_error(parser):
        if args.compare or args.height_study or args.fast:
            raise PtsfError(
                "--interactive is a session of its own; do not combine it with "
                "--compare, --height-study or --fast"
            )
        if args.duration_limit is not None and args.duration_limit < 0:
            raise PtsfError(f"--duration-limit={args.duration_limit!r} must be >= 0")
        scenario = scenario_from_args(args)
        out = args.output_dir or stamped_dir("interactive")
        check_output_dir(out, args.overwrite)
        meshcat = _start_meshcat()
        print(
            "  Open Controls: Restart, Filter: PTSf / ESf rho=4 / ESf rho=1.5 / "
            "none, Quit, and the obstacle sliders; "
            + stop_conditions(args.duration_limit, watch_stdin=True),
            flush=True,
        )
        result = run_interactive(
            scenario,
            meshcat=meshcat,
            duration_limit_s=args.duration_limit,
            output_dir=out,
            overwrite=args.overwrite,
            watch_stdin=True,
        )
    print(format_summary(result.summary))
    print(
        f"  last run: {result.choice}, {result.log.t[-1]:.2f} s simulated; "
        f"achieved real-time rate {result.realtime_rate:.3f}; "
        f"{result.restarts} restart(s); ended by {result.ended_by}"
    )
    print(f"  wrote {out}/summary.json, log.npz, replay.html")
    return 0


def _main_velocity(parser, args) -> int:
    """``--command velocity``: one run on the velocity-commanded arm."""
    with exit_on_error(parser):
        others = [
            name
            for name in ("meshcat", "interactive", "height_study", "fast")
            if getattr(args, name)
        ]
        if others or args.duration_limit is not None:
            flags = ", ".join("--" + n.replace("_", "-") for n in others)
            raise PtsfError(
                f"--command velocity runs one simulation; {flags or '--duration-limit'}"
                " is for --command torque"
            )
        scenario = check_velocity_scenario(scenario_from_args(args))
        out = args.output_dir or stamped_dir(f"{scenario.filter}-velocity")
        check_output_dir(out, args.overwrite)
        log = simulate_with_progress(simulate_velocity, scenario, quiet=args.quiet)
        summary = summarize_velocity(log)
        save_run(out, log, summary, args.overwrite)
    print(format_summary(summary))
    written = [
        n for n in ("summary.json", "log.npz", "replay.html") if (out / n).exists()
    ]
    print(f"  wrote {out}/{', '.join(written)}")
    return 0


def main(argv=None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command == "velocity" and not args.compare:
        return _main_velocity(parser, args)
    if args.interactive:
        return _main_interactive(parser, args)
    if args.duration_limit is not None:
        with exit_on_error(parser):
            if not args.meshcat:
                raise PtsfError("--duration-limit is for --interactive or --meshcat")
            if args.duration_limit < 0:
                raise PtsfError(
                    f"--duration-limit={args.duration_limit!r} must be >= 0"
                )
    if args.compare:
        return _main_compare(parser, args)
    if args.height_study:
        return _main_height_study(parser, args)
    with exit_on_error(parser):
        scenario = scenario_from_args(args)
        out = args.output_dir or default_output_dir(scenario)
        check_output_dir(out, args.overwrite)
        meshcat = _start_meshcat() if args.meshcat else None
        if meshcat is not None and not args.fast:
            log, replay_html = _simulate_live(meshcat, scenario)
            summary = summarize(log)
        else:
            log, summary = run_one(scenario, quiet=args.quiet)
            replay_html = _play_live(meshcat, log) if meshcat else None
        save_run(out, log, summary, args.overwrite, replay_html)
    print(format_summary(summary))
    written = [
        n for n in ("summary.json", "log.npz", "replay.html") if (out / n).exists()
    ]
    print(f"  wrote {out}/{', '.join(written)}")
    if meshcat is not None:
        _serve(meshcat, args.duration_limit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
