"""The one HIL loop: Controller.fmu against the drives of any :class:`hil.link.DriveLink`.

One cycle per control period: the link's SYNC and that cycle's sensors, one controller step,
the torques limited to the torque limit and sent; after them the cycle's record, the
supervisor's check of the safety envelope (:mod:`hil.supervisor`) and the counts. A cycle
without a complete, fresh sensor set sends zero torque and steps the controller on the values
held; ``max_missed`` such cycles in a row end the run. Any doubt ends the run with zero torque
and disabled drives, the reason kept (:class:`StopReason`): what the link raises, a non-finite
torque or any exception (controller_error), SIGINT or SIGTERM (signal; handlers only where
the loop runs on the main thread). A breach of the envelope ends it with ``envelope`` and the
safe stop: the braking stop (:class:`hil.supervisor.BrakingStop`: damping torques from the
drives' own joint rates, until the joints are at rest or its timeout), then the drives
disabled; torque-off where the rates are lost or the braking speeds a joint up.

A dry run (``dry_run=True``) leaves the drives disabled and the controller unloaded: it
records the sensors at zero torque, for :mod:`hil.dry_run`.

What a run writes (:class:`HilRun`): ``hil.csv``, a row per cycle (:data:`TABLE_COLUMNS`),
and ``hil.json``, the :class:`HilSummary`.
"""

from __future__ import annotations

import enum
import json
import logging
import math
import signal
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can
import numpy as np

from ..controller.config import DEFAULT_ADAPTATION_BOUNDS
from ..controller.verdict import runaway
from ..fmus.master import write_table_csv
from ..plant.signals import TORQUES
from ..plant.testbed import CONTROL_PERIOD, TORQUE_LIMIT
from . import clock
from .controller_link import INPUT_NAMES, OUTPUT_NAMES, ControllerLink
from .dry_run import DryRunReport, analyse
from .errors import Stop
from .link import DriveLink
from .realtime import LatencySettings, LatencyTuning
from .supervisor import STOP_STYLES, BrakingStop, Breach, Envelope, Supervisor

log = logging.getLogger(__name__)

CLOCKS = tuple(clock.CLOCKS)  # the emulators' clocks: realtime paces the cycles, lockstep does not


class StopReason(enum.IntEnum):
    """Why a run ended; the values are the DBC's EMERGENCY_STOP reasons (hil/coflex.dbc's table)."""

    completed = 1
    sensor_timeout = 2
    frozen_counter = 3
    out_of_range = 4
    bus_error = 5
    drive_fault = 6
    controller_error = 7
    signal = 8
    drives_not_ready = 9
    configuration = 10  # a node does not offer what the loop needs (its EDS, or what it refuses)
    envelope = 11  # the arms left the safety envelope (hil.supervisor): the safe stop


@dataclass(frozen=True)
class AdapterSettings:
    """How the loop runs.

    ``clock``: ``realtime`` paces cycles at ``period``; ``lockstep`` starts each cycle when the
    last one is done (for a lockstep emulator, whose plant waits for the torques).
    ``deadline``: seconds after SYNC to wait for the sensor frames (default 60 % of the period
    in real time, 2 s in lockstep). ``max_missed``: cycles in a row without a complete fresh
    sensor set before the run stops. ``latency``: the operating-system settings held while
    the loop runs (:class:`hil.realtime.LatencySettings`: PM QoS by default).
    ``envelope``: the safety envelope the supervisor holds the run to (the testbed's by
    default; None: no supervision); ``stop``: how a breach is stopped, ``brake`` (the braking
    stop ``braking``) or ``torque_off``.
    """

    period: float = CONTROL_PERIOD
    clock: str = "realtime"
    deadline: float | None = None
    max_missed: int = 3
    torque_limit: float = TORQUE_LIMIT
    ready_timeout: float = 30.0  # a drive emulator started just before may take its time (numba's compile)
    stop_timeout: float = 0.5
    latency: LatencySettings = field(default_factory=LatencySettings)
    envelope: Envelope | None = field(default_factory=Envelope)
    stop: str = "brake"
    braking: BrakingStop = field(default_factory=BrakingStop)

    def __post_init__(self):
        if not (isinstance(self.period, (int, float)) and math.isfinite(self.period) and self.period > 0):
            raise ValueError(f"period = {self.period!r} s: must be a finite number > 0")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock = {self.clock!r}: expected one of {CLOCKS}")
        if self.deadline is not None and not self.deadline > 0:
            raise ValueError(f"deadline = {self.deadline!r} s: must be > 0")
        if self.clock == "realtime" and self.deadline is not None and self.deadline >= self.period:
            raise ValueError(f"deadline = {self.deadline} s: must be shorter than the period {self.period} s")
        if not (isinstance(self.max_missed, int) and self.max_missed >= 1):
            raise ValueError(f"max_missed = {self.max_missed!r}: must be an integer >= 1")
        if not (isinstance(self.ready_timeout, (int, float)) and self.ready_timeout > 0):
            raise ValueError(f"ready_timeout = {self.ready_timeout!r} s: must be > 0")
        if not 0 < self.torque_limit <= TORQUE_LIMIT:
            raise ValueError(f"torque_limit = {self.torque_limit!r} N m: allowed (0, {TORQUE_LIMIT}]")
        if self.envelope is not None and not isinstance(self.envelope, Envelope):
            raise TypeError(f"envelope = {self.envelope!r}: an Envelope, or None for no supervision")
        if self.stop not in STOP_STYLES:
            raise ValueError(f"stop = {self.stop!r}: expected one of {STOP_STYLES}")
        if not isinstance(self.braking, BrakingStop):
            raise TypeError(f"braking = {self.braking!r}: a BrakingStop")

    @property
    def sensor_deadline(self) -> float:
        if self.deadline is not None:
            return self.deadline
        return 0.6 * self.period if self.clock == "realtime" else 2.0


@dataclass
class HilSummary:
    """What a run did, for people and scripts (``hil.json``)."""

    stop_reason: str = "completed"
    detail: str = ""
    cycles: int = 0
    controlled_cycles: int = 0
    deadline_misses: int = 0
    missed_frames: dict = field(default_factory=dict)
    stale_frames: dict = field(default_factory=dict)
    clamped_torques: int = 0
    error_frames: int = 0
    overruns: int = 0
    latency_median_us: float | None = None
    latency_p99_us: float | None = None
    latency_max_us: float | None = None
    latency_histogram: dict = field(default_factory=dict)
    faults: list = field(default_factory=list)
    drives_disabled: bool = False
    shutdown_cycles: int = 0
    protocol: str = ""
    period: float = CONTROL_PERIOD
    clock: str = "realtime"
    controller_guid: str = ""
    controller_parameters: dict = field(default_factory=dict)
    latency_tuning: dict = field(default_factory=dict)
    # the run's verdict from its record (coflex.controller.verdict): completed / ran_away / stopped;
    # a dry run's: completed / checks_failed / stopped
    status: str = "completed"
    ran_away: dict | None = None
    # CiA 402: each drive's watchdogs as configured (node id -> {"rpdo_deadline_ms": ms or None,
    # "heartbeat_consumer_ms": ms or None}); the drives without an RPDO deadline (their EDS has no
    # event timer), whose only protection against a stalled loop is the master's heartbeat (sent by
    # the loop itself then); the drives found in fault at the start (node, joint, error code, reset)
    watchdogs: dict = field(default_factory=dict)
    heartbeat_only: list = field(default_factory=list)
    faults_at_start: list = field(default_factory=list)
    # the safety envelope: its limits (None: not supervised), the breach that ended the run
    # (limit, channel, value, allowed, cycle, time), and the safe stop after it (style, first
    # cycle, cycles, seconds, how it ended, the payload's rates at its start)
    envelope: dict | None = None
    breach: dict | None = None
    braking: dict | None = None
    # a dry run's findings (hil.dry_run.DryRunReport.as_dict)
    dry_run: dict | None = None

    def judge(self, table: np.ndarray) -> None:
        """The status from the record: a run that went the whole way but whose estimated payload
        strayed, whose torques stayed saturated or whose adaptation reached its bound ran away."""
        if self.stop_reason != StopReason.completed.name:
            self.status = "stopped"
            return
        if not len(table) or self.dry_run is not None:  # a dry run's status is its checks' 
            return
        column = lambda names: np.column_stack([table[n] for n in names])
        parameters = self.controller_parameters
        limit = parameters.get("torque_limit")
        self.ran_away = runaway(table["time"], column(("estimated_x", "estimated_y", "estimated_phi")),
                                column(("desired_x", "desired_y", "desired_phi")),
                                column(tuple(f"{s.name}_sent" for s in TORQUES)),
                                column(tuple(f"a_hat_{i}" for i in range(1, 5))),
                                None if limit is None else float(limit),
                                DEFAULT_ADAPTATION_BOUNDS if parameters.get("mode", "adaptive") == "adaptive" else None)
        if self.ran_away is not None:
            self.status = "ran_away"

    def text(self) -> str:
        lat = (f"latency SYNC -> torques: median {self.latency_median_us:.0f} us, p99 {self.latency_p99_us:.0f} us, "
               f"max {self.latency_max_us:.0f} us") if self.latency_median_us is not None else "no cycle completed"
        braking = self.braking
        return (f"HIL run: {self.cycles} cycles ({self.controlled_cycles} with fresh sensors), stop: "
                f"{self.stop_reason}{(' (' + self.detail + ')') if self.detail else ''}\n"
                f"deadline misses {self.deadline_misses}, overruns {self.overruns}, clamped torques "
                f"{self.clamped_torques}, error frames {self.error_frames}; {lat}\n"
                + (f"safe stop: {braking['style']} from cycle {braking['start_cycle']}, {braking['cycles']} cycles "
                   f"({braking['seconds']:.3f} s): {braking['ended']}\n" if braking else "")
                + f"drives disabled at the end: {'yes' if self.drives_disabled else 'NOT CONFIRMED'}"
                + (f"\nRAN AWAY at {self.ran_away['time']:.3f} s: {self.ran_away['reason']}" if self.ran_away else ""))


@dataclass
class HilRun:
    """The per-cycle record (one row per cycle, kept when a run fails) and the summary."""

    table: np.ndarray
    summary: HilSummary

    def write(self, out: Path | str) -> tuple[Path, Path]:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        csv = write_table_csv(out / "hil.csv", self.table)
        path = out / "hil.json"
        path.write_text(json.dumps(asdict(self.summary), indent=2))
        return csv, path


TABLE_COLUMNS = (("cycle", "time", "fresh", "latency", "sensor_wait") + INPUT_NAMES
                 + tuple(f"{n}_sent" if n.startswith("tau_") else n for n in OUTPUT_NAMES))
SENSORS = slice(5, 5 + len(INPUT_NAMES))
OUTPUTS = slice(SENSORS.stop, SENSORS.stop + len(OUTPUT_NAMES))
_SENT = slice(OUTPUTS.start, OUTPUTS.start + 6)
_RATES = slice(SENSORS.start + 6, SENSORS.start + 12)
_POSES = (OUTPUT_NAMES.index("estimated_x"), OUTPUT_NAMES.index("desired_x"), OUTPUT_NAMES.index("a_hat_1"))
LATENCY_BINS_US = tuple(range(0, 1001, 50))  # the histogram's edges; the last bin is open


def cycle_count(stop_time: float | None, cycles: int | None, period: float) -> int:
    """The cycles a run takes: ``cycles``, or those up to ``stop_time`` seconds (exactly one given)."""
    if stop_time is not None and cycles is None:
        if not (math.isfinite(stop_time) and stop_time > 0):
            raise ValueError(f"stop_time = {stop_time!r} s: must be a finite number > 0")
        cycles = round(stop_time / period) + 1
    elif stop_time is not None or cycles is None:
        raise ValueError("give exactly one of stop_time (s) or cycles")
    if cycles < 1:
        raise ValueError(f"cycles = {cycles}: must be >= 1")
    return cycles


def stop_of(error: BaseException) -> tuple[StopReason, str]:
    """Why an exception out of a run's start or loop ends it (an unexpected one is logged with
    its traceback): any doubt ends in zero torque, whatever the protocol."""
    if isinstance(error, Stop):
        return StopReason(error.reason), error.detail
    if isinstance(error, (can.CanError, OSError)):
        return StopReason.bus_error, f"{type(error).__name__}: {error}"
    if isinstance(error, KeyboardInterrupt):
        return StopReason.signal, "KeyboardInterrupt"
    log.error("HIL run stopped by an exception:\n%s", traceback.format_exc())
    return StopReason.controller_error, f"{type(error).__name__}: {error}"


def record_table(rows: np.ndarray) -> np.ndarray:
    """The per-cycle record as a table with the columns TABLE_COLUMNS names."""
    table = np.zeros(len(rows), dtype=[(n, np.float64) for n in TABLE_COLUMNS])
    for i, name in enumerate(TABLE_COLUMNS):
        table[name] = rows[:, i]
    return table


def latency_statistics(latency: np.ndarray) -> dict:
    """Median, p99, max (us) and the histogram (50 us bins up to 1 ms, then one open bin) of
    the cycles' latencies ``latency`` (s; NaN rows left out)."""
    latency = latency[np.isfinite(latency)]
    if not latency.size:
        return {}
    edges = np.concatenate((LATENCY_BINS_US, [np.inf])) * 1e-6
    counts, _ = np.histogram(latency, bins=edges)
    return {"latency_median_us": float(1e6 * np.median(latency)),
            "latency_p99_us": float(1e6 * np.percentile(latency, 99)),
            "latency_max_us": float(1e6 * latency.max()),
            "latency_histogram": {f"{int(1e6 * lo)}-{'inf' if np.isinf(hi) else int(1e6 * hi)} us": int(c)
                                  for lo, hi, c in zip(edges[:-1], edges[1:], counts) if c}}


class HilLoop:
    """Runs ``controller_fmu`` with ``controller_parameters`` against the drives of ``link``
    as ``settings`` say; ``supervisor`` (default: one of ``settings.envelope``) watches the
    arms. ``dry_run``: the drives stay disabled, zero torque, no controller."""

    def __init__(self, link: DriveLink, controller_fmu: Path | str | None, controller_parameters: dict | None = None,
                 settings: AdapterSettings | None = None, cache: Path | None = None,
                 supervisor: Supervisor | None = None, dry_run: bool = False):
        self.link = link
        self.controller_fmu = None if controller_fmu is None else Path(controller_fmu)
        if self.controller_fmu is None and not dry_run:
            raise ValueError("controller_fmu: a Controller.fmu is needed unless it is a dry run")
        self.controller_parameters = dict(controller_parameters or {})
        self.settings = settings or AdapterSettings()
        self.cache = cache
        self.dry_run = dry_run
        envelope = self.settings.envelope
        self.supervisor = supervisor if supervisor is not None else \
            (Supervisor(envelope) if envelope is not None and not dry_run else None)
        self._interrupted: int | None = None
        self.report: DryRunReport | None = None  # a dry run's, after run()

    def run(self, stop_time: float | None = None, cycles: int | None = None) -> HilRun:
        """Run ``cycles`` control cycles (or up to ``stop_time`` seconds); always ends with
        zero torque and disabled drives, and returns what was recorded even on a fault."""
        s = self.settings
        cycles = cycle_count(stop_time, cycles, s.period)
        summary = HilSummary(protocol=self.link.label, period=s.period, clock=s.clock,
                             controller_parameters={} if self.dry_run else self.controller_parameters)
        if self.supervisor is not None:
            summary.envelope = asdict(self.supervisor.envelope)
        self._summary = summary
        braking_cycles = math.ceil(s.braking.timeout / s.period) + 1 if self.supervisor is not None else 0
        self._rows = np.full((cycles + braking_cycles, len(TABLE_COLUMNS)), np.nan)
        self._cycle = -1
        self._breach: Breach | None = None
        controller = None
        previous = self._install_signal_handlers()
        reason, detail = StopReason.completed, ""
        tuning = LatencyTuning(s.latency)  # PM QoS, and the scheduler settings asked for, while it runs
        try:
            tuning.__enter__()
            summary.latency_tuning = dict(tuning.applied)
            if not self.dry_run:
                assert self.controller_fmu is not None  # __init__ requires one unless it is a dry run
                controller = ControllerLink(self.controller_fmu, s.period, self.controller_parameters,
                                            cache=self.cache)
                summary.controller_guid = controller.guid
            self.link.interrupted = self._signal_name
            self.link.start(summary, enable=not self.dry_run)
            self._loop(controller, cycles)
            if self._breach is not None:
                reason, detail = StopReason.envelope, self._breach.text()
                self._safe_stop(self._breach)
        except (Exception, KeyboardInterrupt) as error:  # noqa: BLE001 - any doubt ends in zero torque
            reason, detail = stop_of(error)
            if self._breach is not None:  # a fault during the safe stop: it ends at once, the breach stays the reason
                summary.faults.append({"cycle": self._cycle, "reason": reason.name, "detail": detail})
                reason, detail = StopReason.envelope, self._breach.text()
        finally:
            started = time.perf_counter()
            problems: list[str] = []
            try:
                summary.drives_disabled, problems = self.link.shutdown(reason, max(self._cycle, 0))
            finally:
                summary.shutdown_cycles = math.ceil((time.perf_counter() - started) / s.period)
                self.link.close()
                tuning.__exit__(None, None, None)
                self._restore_signal_handlers(previous)
                if controller is not None:
                    controller.close()
            for problem in problems:
                summary.faults.append({"cycle": self._cycle, "reason": "shutdown", "detail": problem})
        summary.stop_reason, summary.detail = reason.name, detail
        if reason is not StopReason.completed:
            summary.faults.append({"cycle": self._cycle, "reason": reason.name, "detail": detail})
            log.warning("HIL run stopped at cycle %d: %s (%s)", self._cycle, reason.name, detail)
        rows = self._rows[:max(self._cycle + 1, 0)]
        for name, value in latency_statistics(rows[:, 3]).items():
            setattr(summary, name, value)
        table = record_table(rows)
        if self.dry_run:
            report = analyse(table)
            summary.dry_run = report.as_dict()
            self.report = report
            if reason is StopReason.completed and not report.passed:
                summary.status = "checks_failed"
        summary.judge(table)
        return HilRun(table, summary)

    # -- the cycle -----------------------------------------------------------------------------
    def _begin(self, k: int, start: float) -> np.ndarray:
        """Up to cycle ``k``'s SYNC: a signal, the pacing, the row."""
        s = self.settings
        if self._interrupted is not None:
            raise Stop(StopReason.signal, f"signal {self._signal_name()}")
        if s.clock == "realtime":
            self.link.idle_until(start + k * s.period)
        self._cycle = k
        self._summary.cycles = k + 1
        row = self._rows[k]
        row[0], row[1] = k, k * s.period
        return row

    def _loop(self, controller: ControllerLink | None, cycles: int) -> None:
        """The control cycles. Between SYNC and the torques little else happens: the cycle's
        record is a few stores on the way (kept when a stop is raised), its counts and the
        supervisor's check come after the torques have gone out."""
        s = self.settings
        link, summary, supervisor = self.link, self._summary, self.supervisor
        limit = s.torque_limit
        deadline = s.sensor_deadline
        held = None
        missed_in_row = 0
        zero = [0.0] * 6
        start = time.perf_counter()
        for k in range(cycles):
            row = self._begin(k, start)
            t_sync = time.perf_counter()
            sensors = link.sample(k, deadline)
            row[4] = time.perf_counter() - t_sync
            fresh = sensors is not None
            link.health(k, fresh)
            if fresh:
                held = sensors
                missed_in_row = 0
            else:
                missed_in_row += 1
                summary.deadline_misses += 1
                for name in link.missing():
                    summary.missed_frames[name] = summary.missed_frames.get(name, 0) + 1
                if missed_in_row >= s.max_missed:
                    raise link.lost(missed_in_row, deadline)
            tau = zero
            outputs = None
            if held is not None and controller is not None:
                row[SENSORS] = held
                outputs = controller.step(held)  # a missed cycle steps on held values; its output is not sent
                row[OUTPUTS] = outputs
                commanded = outputs[:6].tolist()
                if not all(map(math.isfinite, commanded)):
                    raise Stop(StopReason.controller_error, f"controller torques not finite: {commanded}")
                limited = [limit if x > limit else max(x, -limit) for x in commanded]
                if fresh:
                    tau = limited
            elif fresh:
                row[SENSORS] = held
            link.command(k, tau)
            t_torques = time.perf_counter()
            row[2], row[3] = float(fresh), t_torques - t_sync
            if outputs is not None:
                summary.clamped_torques += sum(a != b for a, b in zip(limited, commanded))
            row[_SENT] = tau
            if fresh:
                summary.controlled_cycles += 1
            if s.clock == "realtime" and t_torques - t_sync > s.period:
                summary.overruns += 1
            link.after_cycle()
            if supervisor is not None and fresh and outputs is not None:
                self._breach = self._check(supervisor, k, held, outputs, tau)
                if self._breach is not None:
                    log.warning("HIL run left its envelope: %s", self._breach.text())
                    return

    def _check(self, supervisor: Supervisor, k: int, held, outputs: np.ndarray, tau) -> Breach | None:
        """The supervisor on cycle ``k``: the sensors, the controller's estimated and desired
        payload poses and its a_hat, the torques sent."""
        estimated, desired, a_hat = _POSES
        return supervisor.check(k, k * self.settings.period, held[:6], held[6:12], held[12:],
                                outputs[estimated:estimated + 3], outputs[desired:desired + 3], tau,
                                outputs[a_hat:a_hat + 4])

    def _safe_stop(self, breach: Breach) -> None:
        """After a breach: the braking stop (damping torques from each drive's own joint rate,
        within the torque limit) from the next cycle until every joint is at rest for the
        stop's ``rest_cycles`` or its timeout; torque-off at once where the style says so,
        the rates are lost, or the fastest joint grows faster than a quarter above the fastest
        at the breach (a drive that does not brake: its torque sign inverted, say)."""
        s = self.settings
        brake = s.braking
        link, summary = self.link, self._summary
        first = self._cycle + 1
        report = {"style": s.stop, "start_cycle": first, "cycles": 0, "seconds": 0.0, "ended": ""}
        summary.breach = asdict(breach)
        summary.braking = report
        if s.stop == "torque_off":
            report["ended"] = "torque off at once"
            return
        omega0 = np.abs(self._rows[self._cycle, _RATES])
        # the chain's joints trade motion while it is braked, but its energy only falls: the
        # fastest joint faster than this is a drive that does not brake
        bound = 1.25 * float(omega0.max()) + 0.1  # rad/s
        report["rates_at_start"] = omega0.tolist()
        quiet = 0
        limit = min(brake.torque_limit, s.torque_limit)
        start = time.perf_counter() - first * s.period
        for k in range(first, first + math.ceil(brake.timeout / s.period)):
            row = self._begin(k, start)
            t_sync = time.perf_counter()
            sensors = link.sample(k, s.sensor_deadline)
            row[4] = time.perf_counter() - t_sync
            link.health(k, sensors is not None)
            report["cycles"] = k - first + 1
            report["seconds"] = (k - first + 1) * s.period
            if sensors is None:
                link.command(k, [0.0] * 6)
                row[2], row[3] = 0.0, time.perf_counter() - t_sync
                row[_SENT] = 0.0
                report["ended"] = f"sensors lost at cycle {k}: torque off"
                return
            omega = sensors[6:12]
            tau = np.clip(brake.torques(omega), -limit, limit).tolist()
            link.command(k, tau)
            row[2], row[3] = 1.0, time.perf_counter() - t_sync
            row[SENSORS] = sensors
            row[_SENT] = tau
            link.after_cycle()
            fastest = int(np.argmax(np.abs(omega)))
            if abs(omega[fastest]) > bound:
                report["ended"] = (f"omega_{fastest + 1} = {omega[fastest]:.4g} rad/s rose above {bound:.4g} rad/s "
                                   f"(1.25 times the fastest joint's rate at the breach, + 0.1 rad/s) under the "
                                   f"braking at cycle {k}: torque off")
                return
            quiet = quiet + 1 if brake.at_rest(omega) else 0
            if quiet >= brake.rest_cycles:
                report["ended"] = f"at rest (every joint rate below {brake.rest_rate:g} rad/s for {quiet} cycles)"
                report["rest_seconds"] = (k - first + 1 - quiet) * s.period
                return
        report["ended"] = f"timeout after {brake.timeout:g} s: disabled"

    # -- signals -------------------------------------------------------------------------------
    def _signal_name(self) -> str | None:
        return None if self._interrupted is None else signal.Signals(self._interrupted).name

    def _install_signal_handlers(self):
        """SIGINT and SIGTERM end the run at the next cycle; Python allows handlers on the main
        thread only, so a loop on another thread leaves them to its owner."""
        self._interrupted = None
        if threading.current_thread() is not threading.main_thread():
            return None

        def handler(signum, frame):
            self._interrupted = signum

        return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    @staticmethod
    def _restore_signal_handlers(previous) -> None:
        for sig, old in (previous or {}).items():
            signal.signal(sig, old)


__all__ = ["CLOCKS", "TABLE_COLUMNS", "AdapterSettings", "HilLoop", "HilRun", "HilSummary", "StopReason",
           "cycle_count", "latency_statistics", "record_table", "stop_of"]
