"""The guard's core: one status message in, the safe command out, faults.

Plain Python (no process, no LCM subscription): ``ptsf_drake.tools.guard``
feeds it the bytes of the status and nominal channels and publishes what it
returns. Each valid status runs the filter once (:class:`~ptsf_drake.engine.
FilterEngine`, torque mode, eqs. 25-29) at the filter time ``t = (utime -
utime_0) 1e-6`` s, ``utime_0`` the first valid status's: the status's clock,
never the guard's.

Torques. The Panda's FCI adds gravity compensation to the commanded torque
(drake-franka-driver, franka_driver.cc: "franka::Torques should indicate
desired torques without gravity"), so with ``driver_adds_gravity`` the
nominal and the published command are gravity-free and the filter works on
the full torque ``tau = tau_msg + g(q)`` (``g = -tau_g``, Drake's
``CalcGravityGeneralizedForces``): ``tau_msg_safe = tau_safe - g(q)``.

The answer to each fault (docs/hardware.md):

- **Safe hold** (torque mode): the filter applied to the braking nominal
  ``tau_hold = g(q) - K_d v`` (gravity compensation and joint damping, with
  drake-franka-driver's gains ``K_d``, the torque its own expiry engages), at
  the current status. It brakes the arm and stays safe: the rows still act.
  Over a bus the hold reaches the arm late, and the driver's ``K_d`` damps
  the Panda's light modes at up to 1600 1/s: a delay margin of 1 ms. With
  ``hold_damping_rate`` a > 0 the hold is ``g(q) - a M(q) v`` instead, every
  mode damped at a (margin ``pi / (2 a)``; models/panda_guard.yaml: 20 1/s,
  78 ms, beyond the driver's 50 ms expiry; docs/hardware.md).
- **Nominal stale or missing** (none yet, or the last valid one received more
  than ``nominal_timeout_s`` ago): the safe hold, said once per episode; the
  last nominal is never replayed past its time-out.
- **Malformed nominal** (does not decode, not a torque command, positions or
  velocities in it, wrong joint count, NaN, utime going backwards, an entry
  beyond ``nominal_bound_factor`` times the joint's limit): rejected,
  counted by kind (``reasons``: what is wrong, never the values), logged,
  said once per kind; the last nominal is dropped, so the safe hold until a
  valid one comes.
- **Malformed status** (does not decode, wrong joint count, NaN, utime not
  increasing): rejected, counted by kind, logged; the safe hold computed at
  the last valid status if it is fresh (within the stale window), else
  nothing. Its command's utime is one microsecond after the last command's
  (a driver that drops a repeated utime takes it).
- **A result that contradicts its record** (the safe torque not eq. 28 of
  the logged nu, not finite, or beyond the bound): never published; as the
  filter raising (below). So a failed solve publishes only the documented
  fallback: eq. 29 or the relaxation, or the hold.
- **A foreign command** (on the driver's channel, not published by the
  guard: ``GuardNode`` tells): counted, raised (ALARM), and with
  ``hold_on_foreign_command`` answered by the safe hold.
- **Stale status** (no valid status for ``stale_status_periods`` periods):
  the guard stops publishing (it has no state to compute a torque from) and
  says so once. The safe stop is then the driver's: drake-franka-driver
  expires a torque command ``expire_sec`` after its utime (the guard sends the
  status utime) and engages gravity compensation and damping (sim_arm does
  the same). The guard resumes on the next valid status.
- **Deadlines**: a tick whose command leaves later than one period after its
  status arrived is a missed deadline; statuses skipped (a utime gap of more
  than 1.5 periods, or superseded in the queue) are counted too.
- **Velocity mode** (``engine`` a :class:`~ptsf_drake.bus.velocity.
  VelocityEngine`): nominal and command are velocity commands (``joint_velocity``,
  ``control_mode_expected = 2``), and the safe hold is the filter applied to
  zero velocity (drake-franka-driver's velocity mode resets an expired
  command to zero); the acceleration bound starts from the measured velocity
  at the first status and after a stale stretch (the driver commanded in
  between); the other answers are the same.
- **The filter raising** (never expected): counted, the safe hold, else
  nothing. The guard never raises on a message.
"""

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
from drake import lcmt_panda_command

from ptsf_drake.bus.messages import (
    DecodeStatus,
    DecodeTorqueCommand,
    DecodeVelocityCommand,
    MalformedMessageError,
    Status,
    TorqueCommand,
    VelocityCommand,
)
from ptsf_drake.engine import FilterEngine
from ptsf_drake.errors import ConfigurationError

_log = logging.getLogger("ptsf_drake.bus")

#: What a tick did (a log record's ``mode``).
MODE_FILTER = "filter"  # the nominal, filtered
MODE_HOLD = "hold"  # the safe hold, filtered
MODE_SILENT = "silent"  # nothing published

#: The bound of a nominal entry on a joint without a limit (N m or rad/s):
#: far beyond any arm, well within what the QP's arithmetic handles.
NOMINAL_BOUND_UNLIMITED = 1e6


class FilterOutputError(Exception):
    """The filter returned a command its own record contradicts."""


@dataclass
class GuardTick:
    """What :meth:`GuardCore.OnStatus` / :meth:`GuardCore.OnIdle` return."""

    command: lcmt_panda_command | None
    """The command to publish on the driver's channel, or None."""
    record: dict
    """The tick's log record (``ptsf_drake.bus.log``)."""


@dataclass
class GuardCounters:
    """The guard's counts (its summary)."""

    ticks: int = 0
    filtered: int = 0
    holds: int = 0
    silent: int = 0
    malformed_status: int = 0
    malformed_nominal: int = 0
    stale_status_events: int = 0
    stale_nominal_events: int = 0
    missed_deadlines: int = 0
    skipped_status: int = 0
    filter_errors: int = 0
    qp_not_solved: int = 0
    foreign_commands: int = 0
    reasons: dict = field(default_factory=dict)  # malformed: kind -> count


class GuardCore:
    """The guard's logic (module docstring).

    Args:
        engine: the filter, on the robot's model ``engine.plant``: a
            ``FilterEngine`` (torque mode) or a ``VelocityEngine``.
        period_s: the status period (1 ms for the Panda).
        stale_status_periods: k: no valid status for k periods is stale.
        nominal_timeout_s: a nominal older than this (by receipt) is stale.
        hold_damping: K_d of the safe hold, one per joint (N m s/rad).
        hold_damping_rate: a > 0: the safe hold damps every mode at the rate
            a (1/s), ``g(q) - a M(q) v``, instead of ``g(q) - K_d v``.
        driver_adds_gravity: the driver adds g(q) to the command (Panda FCI).
        nominal_bound_factor: k: a nominal entry beyond k times the joint's
            limit is malformed (``NOMINAL_BOUND_UNLIMITED`` for a joint
            without one).
        nominal_limits: the joints' limits of the nominal's quantity; None:
            the plant's effort limits (N m; torque mode) or velocity limits
            (rad/s; velocity mode).
        hold_on_foreign_command: a command on the driver's channel that the
            guard did not publish is answered by the hold (else only counted
            and raised).
        clock: seconds, monotonic; the times given to On* are on it.
    """

    def __init__(
        self,
        engine: FilterEngine,
        *,
        period_s: float,
        stale_status_periods: int = 5,
        nominal_timeout_s: float = 0.02,
        hold_damping,
        hold_damping_rate: float = 0.0,
        driver_adds_gravity: bool = True,
        nominal_bound_factor: float = 10.0,
        nominal_limits=None,
        hold_on_foreign_command: bool = False,
        clock=time.monotonic,
    ):
        plant = engine.plant
        self.n = plant.num_velocities()
        if plant.num_positions() != self.n:
            raise ConfigurationError(
                f"the robot has {plant.num_positions()} positions and {self.n} "
                "velocities: the guard needs one of each per joint"
            )
        if not (isinstance(period_s, int | float) and 0 < period_s < math.inf):
            raise ConfigurationError(f"period_s={period_s!r} must be > 0 (s)")
        if isinstance(stale_status_periods, bool) or not (
            isinstance(stale_status_periods, int) and stale_status_periods >= 1
        ):
            raise ConfigurationError(
                f"stale_status_periods={stale_status_periods!r} must be an integer >= 1"
            )
        if not (
            isinstance(nominal_timeout_s, int | float)
            and 0 < nominal_timeout_s < math.inf
        ):
            raise ConfigurationError(
                f"nominal_timeout_s={nominal_timeout_s!r} must be > 0 (s)"
            )
        kd = np.asarray(hold_damping, dtype=float).reshape(-1)
        if kd.shape != (self.n,) or not np.all(np.isfinite(kd)) or np.any(kd < 0):
            raise ConfigurationError(
                f"hold_damping={list(hold_damping)!r} must be {self.n} finite "
                "numbers >= 0 (N m s/rad)"
            )
        if isinstance(hold_damping_rate, bool) or not (
            isinstance(hold_damping_rate, int | float)
            and 0 <= hold_damping_rate < math.inf
        ):
            raise ConfigurationError(
                f"hold_damping_rate={hold_damping_rate!r} must be a number >= 0 "
                "(1/s; 0: hold_damping's K_d)"
            )
        self.hold_damping_rate = float(hold_damping_rate)
        if isinstance(nominal_bound_factor, bool) or not (
            isinstance(nominal_bound_factor, int | float)
            and 1 <= nominal_bound_factor < math.inf
        ):
            raise ConfigurationError(
                f"nominal_bound_factor={nominal_bound_factor!r} must be a number "
                ">= 1 (times the joint limits)"
            )
        self.engine = engine
        self.mode = getattr(engine, "mode", "torque")
        self._decode = (
            DecodeVelocityCommand if self.mode == "velocity" else DecodeTorqueCommand
        )
        self.plant = plant
        self._context = plant.CreateDefaultContext()
        self.period_s = float(period_s)
        self.stale_s = stale_status_periods * self.period_s
        self.nominal_timeout_s = float(nominal_timeout_s)
        self.hold_damping = kd
        self.driver_adds_gravity = bool(driver_adds_gravity)
        if nominal_limits is not None:
            limit = np.abs(np.asarray(nominal_limits, dtype=float).reshape(-1))
            if limit.shape != (self.n,) or np.any(np.isnan(limit)):
                raise ConfigurationError(
                    f"nominal_limits={list(nominal_limits)!r} must be {self.n} "
                    "numbers (inf: no limit)"
                )
        elif self.mode == "velocity":
            limit = plant.GetVelocityUpperLimits()
        else:
            limit = np.maximum(
                np.abs(plant.GetEffortLowerLimits()), plant.GetEffortUpperLimits()
            )
        self.nominal_bound = np.where(
            np.isfinite(limit), nominal_bound_factor * limit, NOMINAL_BOUND_UNLIMITED
        )
        self.hold_on_foreign_command = bool(hold_on_foreign_command)
        self.clock = clock
        self.counters = GuardCounters()
        self._utime0 = None
        self._status: Status | None = None  # the last valid one
        self._status_received = -math.inf
        self._stale = False  # declared stale (said once)
        self._nominal = None  # (utime, gravity-free torque) of the last valid one
        self._nominal_utime = None
        self._nominal_received = -math.inf
        self._nominal_stale = True  # no nominal yet: the hold, said once
        self._nominal_said = False
        self._faults: list[str] = []  # for the next record
        self._command_utime = None  # of the last command returned
        self._superseded = 0  # statuses superseded since the last valid one

    # ---- the nominal channel ------------------------------------------------

    def OnNominal(self, data: bytes, received_s: float) -> None:
        """A message on the nominal channel (its bytes), received at
        ``received_s`` (on ``clock``)."""
        try:
            utime, torque = self._decode(data, self.n)
            if self._nominal_utime is not None and utime < self._nominal_utime:
                raise MalformedMessageError(
                    f"nominal utime={utime} is before the last one's "
                    f"({self._nominal_utime})",
                    "nominal utime before the last one's",
                )
            beyond = np.abs(torque) > self.nominal_bound
            if beyond.any():
                raise MalformedMessageError(
                    f"nominal {torque[beyond].tolist()} on joints "
                    f"{np.flatnonzero(beyond).tolist()} beyond the bound "
                    f"{self.nominal_bound[beyond].tolist()} (nominal_bound_factor "
                    "times the joint limits)",
                    "nominal beyond the bound",
                )
        except MalformedMessageError as e:
            self._Reject("nominal", e)
            self._nominal = None  # the safe hold until a valid one
            return
        self._nominal = torque
        self._nominal_utime = utime
        self._nominal_received = float(received_s)

    # ---- the status channel -------------------------------------------------

    def OnStatus(self, data: bytes, received_s: float) -> GuardTick:
        """A message on the status channel: the tick (module docstring)."""
        self.counters.ticks += 1
        try:
            status = DecodeStatus(data, self.n)
            last = self._status
            if last is not None and status.utime <= last.utime:
                raise MalformedMessageError(
                    f"status utime={status.utime} is not after the last one's "
                    f"({last.utime})",
                    "status utime not after the last one's",
                )
        except MalformedMessageError as e:
            self._Reject("status", e)
            return self._HoldAtLastStatus(received_s)
        if (self._stale or self._status is None) and hasattr(self.engine, "Restart"):
            self.engine.Restart(status.v)  # velocity mode: the driver commanded
        if self._stale:
            self._Say(f"status back at utime={status.utime}: resuming")
            self._stale = False
        if self._status is None:
            self._utime0 = status.utime
        else:
            gap = (status.utime - self._status.utime) * 1e-6
            if gap > 1.5 * self.period_s:  # those superseded are counted
                missing = round(gap / self.period_s) - 1 - self._superseded
                self.counters.skipped_status += max(missing, 0)
        self._superseded = 0
        self._status, self._status_received = status, float(received_s)
        fresh = (
            self._nominal is not None
            and received_s - self._nominal_received <= self.nominal_timeout_s
        )
        if not fresh and not self._nominal_stale:
            self._nominal_stale = True
            self._nominal_said = False
        if fresh and self._nominal_stale:
            if self._nominal_said:
                self._Say("nominal back: filtering it")
            self._nominal_stale = False
        if self._nominal_stale and not self._nominal_said:
            self._nominal_said = True
            self.counters.stale_nominal_events += 1
            why = "missing" if self._nominal is None else "stale"
            self._Say(
                f"nominal {why} (none valid within {self.nominal_timeout_s:g} s): "
                "the safe hold"
            )
        return self._Tick(status, received_s, hold=self._nominal_stale)

    def _HoldAtLastStatus(self, received_s: float) -> GuardTick:
        """The hold at the last valid status if it is fresh, else nothing; its
        command's utime is one microsecond after the last command's (a
        driver that drops a repeated utime takes it; its expiry counts from
        the state's time)."""
        if self._status is not None and (
            received_s - self._status_received <= self.stale_s
        ):
            return self._Tick(self._status, received_s, hold=True)
        return self._Silent(received_s, None)

    def OnForeignCommand(self, data: bytes, received_s: float) -> bool:
        """A message on the driver's command channel that the guard did not
        publish (``GuardNode`` tells): another publisher reaches the arm past
        the guard. Counted and raised (an error in the log the first time,
        an ALARM in the next record's faults every time); returns whether to
        answer it (``hold_on_foreign_command``: :meth:`AnswerForeignCommand`,
        once however many came)."""
        self.counters.foreign_commands += 1
        why = "a command on the driver's channel that the guard did not publish"
        try:
            utime, _ = self._decode(data, self.n)
            why += f" (utime={utime})"
        except MalformedMessageError as e:
            why += f" ({e})"
        self._faults.append(f"ALARM: {why}")
        if self.counters.foreign_commands == 1:
            _log.error("ALARM: %s; counted (foreign_commands)", why)
        return self.hold_on_foreign_command

    def AnswerForeignCommand(self, received_s: float) -> GuardTick | None:
        """The hold at the last valid status if it is fresh (its utime after
        the last command's, so that it replaces the foreign one), else None."""
        if self._status is None or received_s - self._status_received > self.stale_s:
            return None
        return self._Tick(self._status, received_s, hold=True)

    def NoteSuperseded(self, count: int) -> None:
        """``count`` statuses arrived while the guard was busy and were not
        computed (only the newest is): skipped, counted once (the utime gap
        at the next status leaves them out)."""
        self.counters.skipped_status += int(count)
        self._superseded += int(count)

    def OnIdle(self, now_s: float) -> GuardTick | None:
        """No status handled: declares the status stale once (module
        docstring), returning that record; else None."""
        if self._stale or self._status is None:
            return None
        if now_s - self._status_received <= self.stale_s:
            return None
        self._stale = True
        self.counters.stale_status_events += 1
        self._Say(
            f"status stale: none for {1e3 * (now_s - self._status_received):.1f} ms "
            f"(> {self.stale_s * 1e3:g} ms): publishing stopped; the driver's "
            "command expiry engages its gravity compensation and damping"
        )
        return self._Silent(now_s, self._status)

    # ---- the tick -------------------------------------------------------------

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """g(q) = -tau_g(q), the gravity compensation torque."""
        self.plant.SetPositions(self._context, q)
        return -self.plant.CalcGravityGeneralizedForces(self._context)

    def _Tick(self, status: Status, received_s: float, hold: bool) -> GuardTick:
        t = (status.utime - self._utime0) * 1e-6
        if self.mode == "velocity":  # the hold: zero velocity, filtered
            offset = np.zeros(self.n)
            tau_nom = offset.copy() if hold else self._nominal
        else:
            g = self.gravity(status.q)
            offset = g if self.driver_adds_gravity else np.zeros(self.n)
            if not hold:
                tau_nom = self._nominal + offset
            elif self.hold_damping_rate > 0:  # gravity() set the positions
                M = self.plant.CalcMassMatrix(self._context)
                tau_nom = g - self.hold_damping_rate * (M @ status.v)
            else:
                tau_nom = g - self.hold_damping * status.v
        try:
            result = self.engine.Solve(t, status.q, status.v, tau_nom)
            tau_msg = result.output - offset
            self._CheckResult(result, tau_nom, tau_msg)
        except Exception as e:  # never expected; the guard must not die
            self.counters.filter_errors += 1
            self._faults.append(f"filter raised {type(e).__name__}: {e}")
            if not hold:
                return self._Tick(status, received_s, hold=True)
            return self._Silent(received_s, status)
        mode = MODE_HOLD if hold else MODE_FILTER
        if hold:
            self.counters.holds += 1
        else:
            self.counters.filtered += 1
        if result.status != 0:
            self.counters.qp_not_solved += 1
        utime = status.utime
        if self._command_utime is not None and utime <= self._command_utime:
            utime = self._command_utime + 1  # a hold at the same state
        self._command_utime = utime
        make = VelocityCommand if self.mode == "velocity" else TorqueCommand
        command = make(utime, tau_msg)
        record = self._Record(received_s, status, t, mode)
        record.update(
            command_utime=utime,
            nominal=tau_nom.tolist(),
            safe=result.output.tolist(),
            command=tau_msg.tolist(),
            h=result.h.tolist(),
            active=np.asarray(result.active, dtype=bool).tolist(),
            nu=None if result.nu is None else result.nu.tolist(),
            qp_status=int(result.status),
        )
        latency = self.clock() - received_s
        record["latency_s"] = latency
        if latency > self.period_s:
            self.counters.missed_deadlines += 1
            record["faults"].append(f"deadline missed: {1e3 * latency:.2f} ms")
        return GuardTick(command, record)

    def _CheckResult(self, result, tau_nom, tau_msg) -> None:
        """Raises FilterOutputError unless the command is finite, within the
        nominal bound, and (torque mode) the safe torque is eq. 28 of the
        logged accelerations, ``tau_safe - tau_nom = M (nu - nu_nom)``: a
        command never contradicts its tick's record."""
        if not np.all(np.isfinite(tau_msg)) or np.any(
            np.abs(tau_msg) > self.nominal_bound
        ):
            raise FilterOutputError(f"the command {tau_msg.tolist()} is out of bounds")
        if self.mode == "velocity" or result.nu is None or result.nu_nom is None:
            return
        # gravity() set the positions of the tick's state.
        M = self.plant.CalcMassMatrix(self._context)
        dnu = result.nu - result.nu_nom
        want = M @ dnu
        got = result.output - tau_nom
        scale = 1.0 + np.abs(M).max() * np.abs(dnu).max() + np.abs(got).max()
        if not (np.all(np.isfinite(want)) and np.abs(got - want).max() <= 1e-6 * scale):
            off = np.abs(got - want).max()
            raise FilterOutputError(
                f"the safe torque is not eq. 28 of nu={result.nu.tolist()} "
                f"(qp_status {result.status}): off by {off:.3g} N m"
            )

    def _Silent(self, now_s, status) -> GuardTick:
        self.counters.silent += 1
        t = None if status is None else (status.utime - self._utime0) * 1e-6
        return GuardTick(None, self._Record(now_s, status, t, MODE_SILENT))

    def _Record(self, received_s, status, t, mode) -> dict:
        faults, self._faults = self._faults, []
        return dict(
            received_s=float(received_s),
            utime=None if status is None else status.utime,
            t=t,
            mode=mode,
            q=None if status is None else status.q.tolist(),
            v=None if status is None else status.v.tolist(),
            faults=faults,
        )

    def _Reject(self, channel: str, error: MalformedMessageError) -> None:
        if channel == "status":
            self.counters.malformed_status += 1
        else:
            self.counters.malformed_nominal += 1
        key = f"{channel}: {error.kind}"
        reasons = self.counters.reasons
        reasons[key] = reasons.get(key, 0) + 1
        self._faults.append(f"{channel} rejected: {error}")
        if reasons[key] == 1:
            _log.warning(
                "%s rejected: %s (counted by kind; said once per kind)", channel, error
            )

    def _Say(self, what: str) -> None:
        self._faults.append(what)
        _log.warning("%s", what)

    def Summary(self) -> dict:
        """The counters as a plain dict."""
        c = self.counters
        out = {k: v for k, v in vars(c).items() if k != "reasons"}
        out["reasons"] = dict(c.reasons)
        return out
