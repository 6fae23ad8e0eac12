"""``coflex hil``, ``coflex emulate`` and ``coflex can-budget``: the CAN side of the project."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from coflex.controller.config import IMPLEMENTATIONS
from coflex.fmus.controller_fmu import default as controller_default
from coflex.fmus.plant_fmu import default as plant_default

from .closed_loop import SCENARIOS, scenario_stop_time

RPDO_TIMINGS = ("sync", "arrival")  # hil.cia402.emulator.RPDO_TIMINGS, without importing the CAN stack
RPDO_TIMING_DEFAULT = "sync"


def _protocol(args: argparse.Namespace):
    from coflex.hil import Protocol

    return Protocol.load(args.protocol or ("fd" if args.fd else "classic"))


def _channel(args: argparse.Namespace) -> str:
    """The one CAN channel of the DBC protocols."""
    if not args.channel or len(args.channel) != 1 or "=" in args.channel[0]:
        raise ValueError(f"--channel {args.channel!r}: the DBC protocols run on one CAN interface, e.g. --channel can0")
    return args.channel[0]


def _cia402_buses(args: argparse.Namespace):
    """The bus description and a python-can bus per bus in it (channels from --channel NAME=CHANNEL)."""
    from coflex.hil import open_bus
    from coflex.hil.cia402 import BusDescription

    description = BusDescription.load(args.bus)
    channels = {name: bus.channel for name, bus in description.buses.items()}
    for text in args.channel or []:
        name, _, channel = text.partition("=")
        if name not in channels or not channel:
            raise ValueError(f"--channel {text!r}: expected NAME=CHANNEL with NAME one of {sorted(channels)}")
        channels[name] = channel
    buses = {}
    try:
        for name, channel in channels.items():
            buses[name] = open_bus(args.interface, channel, description.buses[name].bitrate, False, None)
    except Exception:
        for bus in buses.values():
            bus.shutdown()
        raise
    return description, buses, channels


def _envelope(args: argparse.Namespace):
    """The safety envelope of --envelope FILE (default: the testbed's), or None with --no-envelope."""
    from coflex.hil.supervisor import Envelope

    if args.no_envelope:
        if args.envelope:
            raise ValueError("--envelope FILE and --no-envelope: give one of them")
        return None
    return Envelope.load(args.envelope) if args.envelope else Envelope()


def _hil(args: argparse.Namespace) -> int:
    from coflex.hil import AdapterSettings, HilAdapter, open_bus
    from coflex.hil.realtime import LatencySettings

    if args.scenario not in SCENARIOS:
        raise ValueError(f"scenario {args.scenario!r}: expected one of {sorted(SCENARIOS)}")
    if not args.rate > 0:
        raise ValueError(f"rate = {args.rate} Hz: must be > 0")
    if args.dry_run_time is not None and not args.dry_run:
        raise ValueError("--dry-run-time S goes with --dry-run")
    if args.sensors_out is not None and not args.dry_run:
        raise ValueError("--sensors-out FILE goes with --dry-run")
    dry_time = 2.0 if args.dry_run_time is None else args.dry_run_time
    if args.dry_run and not dry_time > 0:
        raise ValueError(f"--dry-run-time {dry_time!r} s: must be > 0")
    protocol = None if args.protocol == "cia402" else _protocol(args)
    channel = None if protocol is None else _channel(args)  # checked before anything is built
    try:
        cpus = tuple(int(c) for c in args.cpus.split(",")) if args.cpus else None
    except ValueError:
        raise ValueError(f"--cpus {args.cpus!r}: expected CPU numbers like 2 or 2,3") from None
    latency = LatencySettings(pm_qos=not args.no_pm_qos, priority=args.priority, cpus=cpus,
                              lock_memory=args.lock_memory)
    settings = AdapterSettings(period=1.0 / args.rate, clock=args.clock, deadline=args.deadline,
                               max_missed=args.max_missed, latency=latency, ready_timeout=args.ready_timeout,
                               envelope=_envelope(args), stop=args.stop.replace("-", "_"))
    out = Path(args.out)
    if args.dry_run:
        fmu = None
    elif args.controller_fmu:
        fmu = Path(args.controller_fmu)
    else:
        from coflex.fmus.build import build_fmus

        fmu = build_fmus(out / "fmus")["Controller"]
    parameters = {**SCENARIOS[args.scenario], "omega_c": args.omega_c, "mu": args.mu,
                  "implementation": args.controller_implementation}
    stop_time = dry_time if args.dry_run else args.stop_time if args.stop_time is not None else scenario_stop_time()
    if not args.quiet:  # the adapter logs every 5 s of waiting for the drives
        logging.basicConfig(format="coflex hil: %(message)s", level=logging.WARNING)
        for name in ("coflex.hil.adapter", "coflex.hil.loop", "coflex.hil.cia402.master"):
            logging.getLogger(name).setLevel(logging.INFO)
    if protocol is None:
        from coflex.hil.cia402.adapter import Cia402Adapter

        description, buses, channels = _cia402_buses(args)
        if not args.quiet:
            print(f"waiting up to {args.ready_timeout:g} s for the nodes of {description.path.name} on "
                  f"{', '.join(f'{n} = {args.interface}:{c}' for n, c in channels.items())}", flush=True)
        try:
            adapter: Cia402Adapter | HilAdapter = Cia402Adapter(
                buses, description, fmu, parameters, settings, reset_faults=args.reset_faults, dry_run=args.dry_run)
            run = adapter.run(stop_time=stop_time)
        finally:
            for bus in buses.values():
                bus.shutdown()
        log_note = ""
    else:
        if not args.quiet:
            print(f"waiting up to {args.ready_timeout:g} s for every node on {args.interface}:{channel} to report "
                  "ready", flush=True)
        assert channel is not None  # checked above with the protocol
        bus = open_bus(args.interface, channel, args.bitrate, protocol.fd, args.data_bitrate)
        try:
            adapter = HilAdapter(bus, protocol, fmu, parameters, settings,
                                 traffic_log=args.log if args.log else out / "traffic.asc", dry_run=args.dry_run)
            run = adapter.run(stop_time=stop_time)
        finally:
            bus.shutdown()
        log_note = f", traffic {args.log or out / 'traffic.asc'}"
    csv, summary = run.write(out)
    if not args.quiet:
        print(run.summary.text())
        print(f"per-cycle table {csv}, summary {summary}{log_note}")
    if args.dry_run:
        return _dry_run_result(args, adapter.loop.report, run.summary, out)
    return 0 if run.summary.stop_reason == "completed" else 1


def _dry_run_result(args: argparse.Namespace, report, summary, out: Path) -> int:
    """The dry run's checks on the terminal and its sensor model in --sensors-out (default
    OUT/sensors.toml), written when the run completed; 0 when it completed and passed."""
    if summary.stop_reason != "completed":
        return 1
    path = Path(args.sensors_out) if args.sensors_out else out / "sensors.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    report.sensor_model().write(path, comment=(
        f"coflex hil --dry-run: {report.samples} samples at {args.rate:g} Hz over {summary.protocol}, "
        f"the drives disabled; the gauges' zero offsets and every joint rate's and gauge's noise RMS measured, "
        f"the rest testbed.md's" + ("" if report.passed else "\nTHE DRY RUN'S CHECKS FAILED: "
                                    + "; ".join(report.problems))))
    if not args.quiet:
        for problem in report.problems:
            print(f"dry run: {problem}")
        print(f"dry run {'passed' if report.passed else 'FAILED'}: {report.samples} samples; sensor model {path}")
    return 0 if report.passed else 1


def _sensor_model(args: argparse.Namespace):
    """--sensors testbed | exact | FILE (a sensor-model TOML, e.g. a dry run's), seeded by --sensor-seed."""
    from coflex.plant import SensorModel

    if args.sensors == "exact":
        return SensorModel.exact()
    if args.sensors == "testbed":
        return SensorModel.testbed(seed=args.sensor_seed)
    path = Path(args.sensors)
    if not path.is_file():
        raise ValueError(f"--sensors {args.sensors!r}: expected testbed, exact or a sensor-model file")
    return SensorModel.load(path).replace(seed=args.sensor_seed)


def _actuators(args: argparse.Namespace):
    """The emulated drives' actuator model: ideal, or testbed.md's (one period of delay, joint
    friction). CiA 402 drives that latch at the next SYNC take one period from sample to torque
    whatever the model: that latching is the delay (an ideal model gets exactly it), never
    added on top."""
    from coflex.plant import ActuatorModel

    period = 1.0 / args.rate
    if args.actuators == "ideal":
        latching = args.protocol == "cia402" and args.rpdo_timing == "sync"
        return ActuatorModel.ideal().replace(delay=period) if latching else ActuatorModel.ideal()
    return ActuatorModel.testbed(delay=period)


def _emulate(args: argparse.Namespace) -> int:
    """The drives of either protocol on the bus until a signal, --max-cycles cycles or
    --idle-timeout s without one (hil.link.serve_until)."""
    from coflex.hil import DriveEmulator, Fault, open_bus
    from coflex.hil.link import serve_until
    from coflex.plant import Plant, default_parameters

    faults = [Fault.parse(text) for text in args.fault or []]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sensors = _sensor_model(args)
    plant = Plant(default_parameters(modes_per_beam=args.modes_per_beam), _actuators(args))
    if args.protocol == "cia402":
        from coflex.hil.cia402 import Cia402Emulator

        description, buses, channels = _cia402_buses(args)
        where = ", ".join(f"{n} = {args.interface}:{c}" for n, c in channels.items())
        try:
            nodes = Cia402Emulator(buses, description, plant, sensors, period=1.0 / args.rate,
                                   faults=tuple(faults), clock=args.clock, rpdo_timing=args.rpdo_timing)
            if not args.quiet:
                print(f"emulating the nodes of {description.path.name} on {where} ({args.clock}, {args.rate:g} Hz, "
                      f"RPDOs acting {'at the next SYNC' if args.rpdo_timing == 'sync' else 'on arrival'})",
                      flush=True)
            serve_until(nodes, stop, args.max_cycles, args.idle_timeout)
        finally:
            for bus in buses.values():
                bus.shutdown()
        if not args.quiet:
            states = {f"joint{d.spec.joint}": d.state.value for d in nodes.drives}
            print(json.dumps({"cycles": nodes.cycle, "plant_time": nodes.plant.time, "states": states}, indent=1))
        return 0
    if args.rpdo_timing != RPDO_TIMING_DEFAULT:
        raise ValueError("--rpdo-timing is CiA 402's (--protocol cia402): the DBC drives apply a torque as it arrives")
    protocol = _protocol(args)
    bus = open_bus(args.interface, _channel(args), args.bitrate, protocol.fd, args.data_bitrate)
    emulator = DriveEmulator(bus, protocol, plant, clock=args.clock, period=1.0 / args.rate, faults=faults,
                             watchdog_cycles=args.watchdog_cycles, sensors=sensors)
    if not args.quiet:
        print(f"emulating {', '.join(protocol.nodes)} on {args.interface}:{_channel(args)} "
              f"({args.clock} clock, {args.rate:g} Hz)", flush=True)
    try:
        serve_until(emulator, stop, args.max_cycles, args.idle_timeout)
    finally:
        bus.shutdown()
    snapshot = emulator.snapshot()
    if args.trace:
        import numpy as np

        trace = emulator.trace()
        columns = np.column_stack([trace["cycle"], trace["time"], trace["payload_pose"], trace["tau"],
                                   trace["enabled"]])
        header = "cycle,time,payload_x,payload_y,payload_phi," + ",".join(f"tau_{n}" for n in range(1, 7)) + \
            "," + ",".join(f"enabled_{u}" for u in snapshot["states"])
        np.savetxt(args.trace, columns, delimiter=",", header=header, comments="", fmt="%.17g")
    if not args.quiet:
        print(json.dumps({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in snapshot.items()}, indent=1))
    return 0


def _cia402_budget(args: argparse.Namespace) -> int:
    from coflex.hil.cia402.budget import cia402_budget
    from coflex.hil.cia402.description import BusDescription, BusDescriptionError

    try:
        description = BusDescription.load(args.bus)
    except BusDescriptionError as error:
        print(f"coflex can-budget: {error}", file=sys.stderr)
        return 2
    budgets = cia402_budget(description, args.rate)
    if args.json:
        print(json.dumps({name: {"rate": b.rate, "bitrate": b.bitrate, "frames_per_cycle": b.frames_per_cycle,
                                 "cycle_bus_time_s": b.cycle_bus_time, "load": b.load} for name, b in budgets.items()},
                         indent=2))
    else:
        for name, budget in budgets.items():
            print(f"{description.path.name}, bus {name} ({description.buses[name].channel}):")
            print(budget.table())
    return 0 if all(b.load <= 1.0 for b in budgets.values()) else 1


def _can_budget(args: argparse.Namespace) -> int:
    from coflex.hil import can_budget

    if args.protocol == "cia402":
        return _cia402_budget(args)
    if args.bus is not None:
        print("coflex can-budget: --bus FILE describes a CANopen layout: use it with --protocol cia402",
              file=sys.stderr)
        return 2
    protocol = _protocol(args)
    budget = can_budget(protocol, args.rate, args.bitrate, fd=args.fd or protocol.fd, data_bitrate=args.data_bitrate)
    if args.json:
        print(json.dumps({"rate": budget.rate, "bitrate": budget.bitrate, "data_bitrate": budget.data_bitrate,
                          "fd": budget.fd, "frames_per_cycle": budget.frames_per_cycle,
                          "cycle_bus_time_s": budget.cycle_bus_time, "load": budget.load}, indent=2))
    else:
        print(f"{protocol.path.name}:")
        print(budget.table())
    return 0 if budget.load <= 1.0 else 1


def _bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", required=True, help="python-can interface, e.g. socketcan")
    parser.add_argument("--channel", action="append", default=None,
                        help="e.g. can0 or vcan0; with --protocol cia402 NAME=CHANNEL for a bus of the description "
                             "(repeatable; default: the channels the description names)")
    parser.add_argument("--bitrate", type=int, default=1_000_000,
                        help="bit/s (default 1000000; on SocketCAN set it with ip link instead)")
    parser.add_argument("--data-bitrate", type=int, default=None, help="CAN FD data phase bit/s")
    parser.add_argument("--fd", action="store_true", help="CAN FD protocol variant (hil/coflex_fd.dbc)")
    parser.add_argument("--protocol", default=None,
                        help="classic, fd or a DBC path (default: classic, fd with --fd), or cia402 (CANopen drives)")
    parser.add_argument("--bus", default=None, metavar="FILE",
                        help="with --protocol cia402: the bus description (default: hil/cia402/testbed.toml)")
    rate = 1.0 / controller_default("sample_period")
    parser.add_argument("--rate", type=float, default=rate, help=f"control rate, Hz (default {rate:g})")


def add_commands(sub) -> None:
    hil = sub.add_parser("hil", help="run Controller.fmu against the testbed's drives over CAN")
    _bus_arguments(hil)
    hil.add_argument("--scenario", default="adaptive", help=f"one of {sorted(SCENARIOS)} (default adaptive)")
    hil.add_argument("--stop-time", type=float, default=None, help="s (default 22 = 5 T + 2 s hold)")
    hil.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime",
                     help="realtime paces the cycles; lockstep runs them back to back (lockstep emulator)")
    hil.add_argument("--deadline", type=float, default=None,
                     help="s after SYNC to wait for sensor frames (default 60 %% of the period; 2 s in lockstep)")
    hil.add_argument("--max-missed", type=int, default=3, help="cycles in a row without fresh sensors (default 3)")
    hil.add_argument("--ready-timeout", type=float, default=30.0,
                     help="s to wait for every drive to report ready, and then enabled (default 30)")
    hil.add_argument("--reset-faults", action="store_true",
                     help="cia402: reset a drive found in fault at the start (controlword bit 7), once its "
                          "cause is cleared (default: refuse to start, naming the drive and its error code)")
    hil.add_argument("--mu", type=float, default=controller_default("mu"),
                     help=f"mu-tip weight (default: {controller_default('mu'):g})")
    hil.add_argument("--omega-c", type=float, default=controller_default("omega_c"),
                     help=f"Omega_c, rad/s (default: {controller_default('omega_c'):g})")
    hil.add_argument("--controller-fmu", default=None, help="an existing Controller.fmu (default: build one)")
    hil.add_argument("--controller-implementation", choices=IMPLEMENTATIONS, default="compiled",
                     help="the control law as one numba call (compiled, the default: a doStep takes about 11 us) "
                          "or the co-simulation's Python reference (python: about 70 us)")
    hil.add_argument("--out", default="results/hil", help="folder for hil.csv, hil.json, traffic.asc")
    hil.add_argument("--log", default=None, help="traffic log file; .asc, .blf, .log, ... (python-can)")
    hil.add_argument("--no-pm-qos", action="store_true",
                     help="do not hold /dev/cpu_dma_latency at 0 us during the run (held by default)")
    hil.add_argument("--priority", type=int, default=None, help="SCHED_FIFO priority 1-99 (default: none)")
    hil.add_argument("--cpus", default=None, help="CPUs to run on, e.g. 1 or 2,3 (default: all)")
    hil.add_argument("--lock-memory", action="store_true", help="mlockall for the run")
    hil.add_argument("--envelope", default=None, metavar="FILE",
                     help="the safety envelope, a TOML file of hil.supervisor.Envelope's limits (default: the "
                          "testbed's, docs/hil.md); a breach ends the run with stop reason envelope")
    hil.add_argument("--no-envelope", action="store_true", help="no supervision of what the arms do")
    hil.add_argument("--stop", choices=("brake", "torque-off"), default="brake",
                     help="how a breach of the envelope is stopped: the braking stop (damping torques from the "
                          "drives' rates until at rest, the default) or torque-off at once")
    hil.add_argument("--dry-run", action="store_true",
                     help="commissioning: the drives stay disabled at zero torque, no controller; every node and "
                          "signal checked against the initial pose, the gauges' zero offsets and every channel's "
                          "noise measured and written as a sensor model (--sensors-out)")
    hil.add_argument("--dry-run-time", type=float, default=None, metavar="S",
                     help="seconds a dry run samples (default 2)")
    hil.add_argument("--sensors-out", default=None, metavar="FILE",
                     help="the dry run's sensor model (TOML; default OUT/sensors.toml), for coflex run --sensors "
                          "FILE and coflex emulate --sensors FILE")
    hil.add_argument("--quiet", action="store_true")
    hil.set_defaults(run=_hil)

    emulate = sub.add_parser("emulate", help="play the testbed's drives and strain amplifier on a CAN bus")
    _bus_arguments(emulate)
    emulate.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    emulate.add_argument("--fault", action="append", metavar="SPEC",
                         help="kind[:target][=seconds]@start[+cycles], e.g. drop:ENCODER_ARM1@100+5, with "
                              "--protocol cia402 freeze:joint2@300 (targets joint1-6, amplifier) (repeatable)")
    emulate.add_argument("--modes-per-beam", type=int, default=plant_default("modes_per_beam"))
    emulate.add_argument("--sensors", default="testbed", metavar="testbed|exact|FILE",
                         help="the encoders, joint rates and gauges as the testbed's (counts, resolution, "
                              "1 microstrain of noise; the default), exact, or a sensor-model file (TOML, e.g. "
                              "the one coflex hil --dry-run writes)")
    emulate.add_argument("--rpdo-timing", choices=RPDO_TIMINGS, default=RPDO_TIMING_DEFAULT,
                         help="cia402: synchronous RPDOs act at the next SYNC (sync, CiA 301's: one period from "
                              f"sample to torque) or on arrival (an idealized drive) (default {RPDO_TIMING_DEFAULT})")
    emulate.add_argument("--sensor-seed", type=int, default=0, help="seed of the sensor noise (default 0)")
    emulate.add_argument("--actuators", choices=("ideal", "testbed"), default="ideal",
                         help="the drives apply each torque as it arrives (with --protocol cia402 and --rpdo-timing "
                              "sync: at the next SYNC) on frictionless joints (ideal; the default) "
                              "or as the testbed's: one control period after its sample, against 0.1 N m Coulomb and "
                              "0.01 N m s/rad viscous friction per joint")
    emulate.add_argument("--watchdog-cycles", type=int, default=3)
    emulate.add_argument("--max-cycles", type=int, default=None)
    emulate.add_argument("--idle-timeout", type=float, default=None, help="s without frames before exiting")
    emulate.add_argument("--trace", default=None, help="CSV of the plant per cycle")
    emulate.add_argument("--quiet", action="store_true")
    emulate.set_defaults(run=_emulate)

    budget = sub.add_parser("can-budget", help="frames per cycle and worst-case bus load of the protocol")
    budget.add_argument("--rate", type=float, default=1.0 / controller_default("sample_period"),
                        help=f"control rate, Hz (default {1.0 / controller_default('sample_period'):g})")
    budget.add_argument("--bitrate", type=float, default=1e6, help="(nominal) bit/s (default 1e6)")
    budget.add_argument("--fd", action="store_true", help="the CAN FD variant")
    budget.add_argument("--data-bitrate", type=float, default=None, help="CAN FD data bit/s (default 5e6)")
    budget.add_argument("--protocol", default=None,
                        help="classic, fd or a DBC path, or cia402 (CANopen drives, one table per bus)")
    budget.add_argument("--bus", default=None, metavar="FILE",
                        help="with --protocol cia402: the bus description (default: hil/cia402/testbed.toml)")
    budget.add_argument("--json", action="store_true")
    budget.set_defaults(run=_can_budget)


__all__ = ["add_commands"]
