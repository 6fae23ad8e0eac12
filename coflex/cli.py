"""The ``coflex`` command: one subcommand per job."""

from __future__ import annotations

import argparse
import json
import sys
import threading

from coflex.fmus.controller_fmu import default as controller_default
from coflex.plant import ParameterError, PlantError, SensorModel, default_parameters
from coflex.plant.modal import JOINT_CONDITIONS, modal_analysis

from .run import RunSettings

RUN = RunSettings()  # coflex run's defaults, from the FMUs' parameter tables


def _modes(args: argparse.Namespace) -> int:
    params = default_parameters(modes_per_beam=args.modes_per_beam)
    result = modal_analysis(params, joints=args.joints)
    frequencies = [float(f) for f in result.frequencies_hz]
    if args.json:
        json.dump({"joints": args.joints, "modes_per_beam": args.modes_per_beam,
                   "rigid_modes": result.rigid_modes, "frequencies_hz": frequencies},
                  sys.stdout, indent=2)
        sys.stdout.write("\n")
        return 0
    print(f"Natural frequencies, joints {args.joints}, {args.modes_per_beam} modes per beam "
          f"({result.rigid_modes} rigid modes dropped), at the initial configuration:")
    for k, f in enumerate(frequencies, start=1):
        print(f"  {k:3d}  {f:12.4f} Hz")
    return 0


def _build_fmus(args: argparse.Namespace) -> int:
    from coflex.fmus.build import build_fmus
    from coflex.fmus.native import NativeBuildError, TargetPython

    try:
        target = TargetPython.of(args.python)
        fmus = build_fmus(args.out, python=target, standalone=args.standalone)
    except NativeBuildError as error:
        print(f"coflex build-fmus: {error}", file=sys.stderr)
        return 2
    for name, path in fmus.items():
        print(f"{name}: {path}")
    if args.standalone:
        print(f"standalone: each carries Python {target.version} and its packages; in the environment "
              f"{target.prefix} it runs in process, in any other host in a worker process "
              "(COFLEX_FMU_PROCESS=in|out forces one path)")
    else:
        print(f"for Python {target.version} ({target.executable}); hosts without Python load "
              f"{target.libpython or 'nothing: this interpreter has no shared libpython, so only Python hosts work'}")
    return 0


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from coflex.fmus.build import build_fmus
    from coflex.plant.jit import use_single_thread_refcounts

    if threading.active_count() == 1:  # a process of its own: its co-simulations run in this thread alone
        use_single_thread_refcounts()  # (plant.jit); not beside other threads (a test runner, a notebook)

    from .closed_loop import SCENARIOS, SETTINGS
    from .run import run_scenarios, summary_table

    unknown = [s for s in args.scenario or [] if s not in SCENARIOS]
    if unknown:
        raise ParameterError(f"unknown scenario(s) {unknown}: expected any of {sorted(SCENARIOS)}")
    settings = RunSettings(
        scenarios=tuple(args.scenario) if args.scenario else tuple(SCENARIOS),
        stop_time=args.stop_time, step=args.step, modes_per_beam=args.modes_per_beam, mu=args.mu,
        omega_c=args.omega_c, load_share=args.load_share, ordering=args.ordering,
        settings=tuple(args.setting) if args.setting else tuple(SETTINGS), seed=args.seed,
        estimator=args.estimator, observer_bandwidth_hz=args.observer_bandwidth, torque_limit=args.torque_limit,
        actuation_delay=args.actuation_delay, coulomb_friction=args.coulomb_friction,
        viscous_friction=args.viscous_friction,
        sensors=None if args.sensors is None else SensorModel.load(args.sensors),
        controller_delay=args.controller_delay, adapt_friction=args.adapt_friction)
    out = Path(args.out)
    fmus = build_fmus(out / "fmus")
    summary = run_scenarios(fmus, out, settings, quiet=args.quiet)
    print(summary_table(summary))
    print(f"results, metrics.json and figures in {out}/")
    if args.animate:
        from .animate import animate_file

        for setting, scenarios in summary.items():
            for name, entry in scenarios.items():
                if entry.get("simulated_time", 0.0) > 0.0:  # a run that did not start has no rows
                    print(f"animation: {animate_file(out / setting / f'{name}.csv')}")
    # a scenario that stops mid-run (the plant leaving its workspace) is a result; one that
    # could not start (bad parameters) is an error
    return 2 if any(m.get("simulated_time", 0.0) == 0.0 for s in summary.values() for m in s.values()) else 0


def _stability(args: argparse.Namespace) -> int:
    from coflex.plant import ActuatorModel, SensorModel

    from . import stability
    from .closed_loop import SCENARIOS, SETTINGS, scenario_config

    if args.scenario not in SCENARIOS:
        raise ValueError(f"scenario {args.scenario!r}: expected one of {sorted(SCENARIOS)}")
    if not (args.rate > 0):
        raise ValueError(f"rate = {args.rate} Hz: must be > 0")
    setting = SETTINGS.get(args.setting, {"controller": {}, "sensors": SensorModel.exact(),
                                          "actuators": ActuatorModel.ideal()})
    changes = {k: v for k, v in (("mode", args.mode), ("load_share", args.load_share), ("mu", args.mu),
                                 ("omega_c", args.omega_c), ("estimator", args.estimator),
                                 ("observer_bandwidth_hz", args.bandwidth)) if v is not None}
    ideal = args.ideal_payload_sensor or setting["controller"].get("ideal_payload_sensor", False)
    config = scenario_config(args.scenario, sample_period=1.0 / args.rate, modes_per_beam=args.controller_modes,
                             ideal_payload_sensor=ideal, **changes)
    actuators = setting["actuators"]
    if args.friction is False:
        actuators = actuators.replace(coulomb_friction=0.0, viscous_friction=0.0)
    elif args.friction:
        actuators = actuators.replace(coulomb_friction=ActuatorModel.testbed().coulomb_friction,
                                      viscous_friction=ActuatorModel.testbed().viscous_friction)
    if args.delay is not None:
        actuators = actuators.replace(delay=args.delay)
    sensors = setting["sensors"].replace(seed=args.seed)
    plant = default_parameters(modes_per_beam=args.plant_modes)
    if args.payload_mass is not None:
        if not args.payload_mass > 0:
            raise ValueError(f"payload mass = {args.payload_mass} kg: must be > 0")
        plant = plant.scaled(payload_mass=args.payload_mass / plant.payload.mass)
    run = {"stop_time": args.stop_time, "window": args.window, "stride": args.stride}
    if args.delay_margin:
        return _delay_margins(args, config, plant, actuators, sensors, run)
    if args.m_hat:
        masses = [float(m) for m in args.m_hat.split(",")]
        report = stability.held_masses(config, masses, plant, actuators)
    else:
        times = [float(t) for t in args.times.split(",")] if args.times else None
        report = stability.analyze(config, times=times, plant_parameters=plant, actuators=actuators,
                                   sensors=sensors, **{k: v for k, v in run.items() if v is not None})
    if args.json:
        json.dump(report.as_dict(), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(stability.table(report))
    if args.figure:
        stability.plot({f"{config.estimator}": report}, args.figure, x="m_hat" if args.m_hat else "time")
        if not args.json:
            print(f"figure: {args.figure}")
    return 0 if report.stable else 3


def _delay_margins(args: argparse.Namespace, config, plant, actuators, sensors, run: dict) -> int:
    """coflex stability --delay-margin: the margins at rest and along the motion."""
    from dataclasses import asdict

    import numpy as np

    from . import stability

    period = config.sample_period
    rest = stability.delay_margin_at_rest(config, plant, actuators)
    if not args.json:
        print(stability.heading(stability.config_summary(config), actuators.as_dict(),
                                stability.signals_summary(sensors)))
        print(rest.describe(period) + " (a_hat at its initial value; the loop's spectral radius, exact there)")

    def progress(delay, report):
        if not args.json:
            verdict = "stable" if report.stable else "NOT stable"
            number = f"largest exponent {report.largest_exponent:+.4f} 1/s" if report.windows else report.error
            print(f"  delay {1e3 * delay:7.4g} ms: {verdict} along the motion ({number})", flush=True)

    motion = stability.delay_margin_along_motion(config, plant, actuators, sensors, progress=progress,
                                                 **{k: v for k, v in run.items() if v is not None})
    if args.json:
        json.dump({"config": stability.config_summary(config), "actuators": actuators.as_dict(),
                   "at_rest": asdict(rest), "along_the_motion": asdict(motion)}, sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        print(motion.describe(period) + " (by the verdict along the motion; a run per delay tried)")
    if args.figure:
        top = max(2.0 * (rest.unstable or rest.margin or period), 4 * period)
        delays = np.linspace(0.0, top, round(top / (0.125 * period)) + 1)
        label = f"{args.scenario}, {config.estimator}" + (", ideal payload sensor" if config.ideal_payload_sensor
                                                          else "")
        stability.plot_delay({label: (delays.tolist(), stability.rest_radii(config, delays, plant, actuators), rest)},
                             args.figure, period, {label: motion})
        if not args.json:
            print(f"figure: {args.figure}")
    return 0 if motion.margin is not None else 3


def _animate(args: argparse.Namespace) -> int:
    from .animate import main as animate

    return animate(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="coflex", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    modes = sub.add_parser("modes", help="natural frequencies of the closed chain at rest")
    modes.add_argument("--joints", choices=JOINT_CONDITIONS, default="free",
                       help="joints locked, or free with the rotor inertias (default: free)")
    modes.add_argument("--modes-per-beam", type=int, default=3, metavar="N",
                       help="assumed modes per beam (default: 3)")
    modes.add_argument("--json", action="store_true",
                       help='print a JSON object with key "frequencies_hz" (ascending, non-zero)')
    modes.set_defaults(run=_modes)

    build = sub.add_parser("build-fmus", help="build Plant.fmu and Controller.fmu")
    build.add_argument("--out", default="build/fmus", help="output folder (default: build/fmus)")
    build.add_argument("--python", metavar="PATH",
                       help="the interpreter the FMUs run in (its environment needs numpy, scipy, numba and "
                            "pythonfmu; default: this one)")
    build.add_argument("--standalone", action="store_true",
                       help="each FMU carries that interpreter, its standard library and the packages it imports, "
                            "and runs where none of them is installed, in any FMI host (docs/fmus.md)")
    build.set_defaults(run=_build_fmus)

    run = sub.add_parser("run", help="co-simulate the paper's scenarios through the two FMUs")
    run.add_argument("--out", default="results", help="output folder (default: results)")
    run.add_argument("--scenario", action="append", metavar="NAME",
                     help="pd, fixed, adaptive or adaptive_c1_0.25 (repeatable; default: all four)")
    run.add_argument("--stop-time", type=float, default=22.0, help="s (default: 22 = 5 T + 2 s hold)")
    run.add_argument("--step", type=float, default=RUN.step,
                     help=f"communication step and controller sample period, s (default: {RUN.step:g})")
    run.add_argument("--modes-per-beam", type=int, default=RUN.modes_per_beam,
                     help=f"plant modes per beam (default: {RUN.modes_per_beam})")
    run.add_argument("--mu", type=float, default=RUN.mu, help=f"mu-tip weight (default: {RUN.mu:g})")
    run.add_argument("--omega-c", type=float, default=RUN.omega_c, help=f"Omega_c, rad/s (default: {RUN.omega_c:g})")
    run.add_argument("--load-share", type=float, default=None, help="C1 for every scenario (default: each "
                     "scenario's own)")
    run.add_argument("--ordering", choices=("gauss-seidel", "jacobi"), default="gauss-seidel")
    run.add_argument("--setting", action="append", choices=("paper", "testbed"),
                     help="paper (true payload pose, exact signals, ideal actuators) or testbed (estimated from "
                     "encoders and gauges with the testbed's sensor and actuator imperfections); repeatable "
                     "(default: both)")
    run.add_argument("--controller-delay", type=float, default=None, metavar="S",
                     help="the actuation delay the controller predicts over, in both settings (default: each "
                     "setting's: 0, the paper's law, in the paper's; one control period in the testbed's)")
    run.add_argument("--adapt-friction", action="store_true", default=RUN.adapt_friction,
                     help="adapt each joint's Coulomb and viscous friction as well (default: the paper's law)")
    run.add_argument("--sensors", metavar="FILE", help="the testbed setting's sensor model from a TOML file (as "
                     "coflex.plant.SensorModel.write writes it, e.g. the offsets and noise a HIL dry run measured; "
                     "default: testbed.md's)")
    run.add_argument("--actuation-delay", type=float, default=RUN.actuation_delay, metavar="S",
                     help="the testbed setting's delay from a torque's sample to the instant it acts, s "
                     f"(default: {RUN.actuation_delay:g}, one control period)")
    run.add_argument("--coulomb-friction", type=float, default=RUN.coulomb_friction, metavar="NM",
                     help=f"the testbed setting's Coulomb friction at every joint, N m (default: {RUN.coulomb_friction:g})")
    run.add_argument("--viscous-friction", type=float, default=RUN.viscous_friction, metavar="NMS",
                     help="the testbed setting's viscous friction at every joint, N m s/rad (default: "
                     f"{RUN.viscous_friction:g})")
    run.add_argument("--seed", type=int, default=0, help="the testbed setting's sensor noise seed (default: 0)")
    run.add_argument("--torque-limit", type=float, default=RUN.torque_limit,
                     help=f"joint torque saturation, N m (default: {RUN.torque_limit:g})")
    run.add_argument("--estimator", choices=("observer", "derivative"), default=RUN.estimator,
                     help=f"the payload rate estimator (default: {RUN.estimator}; see coflex stability)")
    run.add_argument("--observer-bandwidth", type=float, default=RUN.observer_bandwidth_hz,
                     help=f"the payload observer's bandwidth, Hz (default: {RUN.observer_bandwidth_hz:g}; at most a "
                     "quarter of the sample rate)")
    run.add_argument("--quiet", action="store_true", help="no progress bar")
    run.add_argument("--animate", action="store_true", help="also write a GIF of each run beside its table "
                     "(see coflex animate; default: off)")
    run.set_defaults(run=_run)

    from .animate import add_arguments as add_animate_arguments

    animate = sub.add_parser("animate", help="animate a run: the arms, their beams' deflection (exaggerated), "
                             "the payload and its desired pose, from a coflex run table or a hil.csv")
    add_animate_arguments(animate)
    animate.set_defaults(run=_animate)

    stable = sub.add_parser("stability", help="linear stability of the sampled closed loop (plant, hold, "
                            "delay, controller, estimator): its growth along the run (the verdict, exit status 3 "
                            "when not stable), frozen-time eigenvalues, delay margins")
    stable.add_argument("--scenario", default="adaptive", help="pd, fixed, adaptive or adaptive_c1_0.25 "
                        "(default: adaptive)")
    stable.add_argument("--rate", type=float, default=1.0 / RUN.step,
                        help=f"controller sample rate, Hz (default: {1.0 / RUN.step:g})")
    stable.add_argument("--mode", choices=("pd", "fixed", "adaptive"), help="override the scenario's mode")
    stable.add_argument("--load-share", type=float, help="C1 (default: the scenario's)")
    stable.add_argument("--mu", type=float, help=f"mu-tip weight (default: {controller_default('mu'):g})")
    stable.add_argument("--omega-c", type=float, help="Omega_c, rad/s (default: 4)")
    stable.add_argument("--estimator", choices=("observer", "derivative"), help="payload rate estimator "
                        f"(default: {controller_default('estimator')})")
    stable.add_argument("--bandwidth", type=float, help="the observer's bandwidth, Hz (default: "
                        f"{controller_default('observer_bandwidth_hz'):g})")
    stable.add_argument("--ideal-payload-sensor", action="store_true", help="feed back the true payload pose")
    stable.add_argument("--controller-modes", type=int, default=controller_default("modes_per_beam"),
                        help="modes per beam of the controller's "
                        "model (default: 2)")
    stable.add_argument("--plant-modes", type=int, default=RUN.modes_per_beam,
                        help=f"modes per beam of the plant (default: {RUN.modes_per_beam})")
    stable.add_argument("--payload-mass", type=float, help="the plant's payload mass, kg (default: 15.7)")
    stable.add_argument("--setting", choices=("paper", "testbed"),
                        help="paper (the true payload pose fed back, exact signals, ideal actuators) or testbed "
                        "(the pose estimated; the run through the testbed's sensor noise and rounding, linearized "
                        "as exact; its actuators: one period of delay and joint friction) (default: neither: the "
                        "pose estimated, exact signals, ideal actuators)")
    stable.add_argument("--delay", type=float, metavar="S", help="actuation delay from a torque's sample to the "
                        "instant it acts, s, any value >= 0 (default: the setting's; 0 without one)")
    stable.add_argument("--friction", action=argparse.BooleanOptionalAction, default=None,
                        help="testbed.md's joint friction in the plant (default: the setting's; linearized at rest "
                        "it is a stiff damper, see docs/stability.md)")
    stable.add_argument("--seed", type=int, default=0, help="the testbed setting's sensor noise seed (default: 0)")
    stable.add_argument("--times", help="instants of the run for the frozen-time eigenvalues (a diagnostic), s, "
                        "comma-separated (default: every second of the run and its end)")
    stable.add_argument("--stop-time", type=float, metavar="S", help="length of the run, s (default: 22 = 5 T + "
                        "2 s hold)")
    stable.add_argument("--window", type=float, metavar="S", help="the windows the growth along the run is "
                        "measured over, s (default: the trajectory's period T = 4 s)")
    stable.add_argument("--stride", type=int, metavar="N", help="linearize every N-th sample along the run "
                        "(default: 10)")
    stable.add_argument("--m-hat", help="instead: at rest with m_hat held at these masses, kg, comma-separated")
    stable.add_argument("--delay-margin", action="store_true", help="instead: the largest delay that keeps the "
                        "loop stable, at rest (exact, cheap) and along the motion (a run per delay tried: minutes)")
    stable.add_argument("--json", action="store_true", help="print the report as JSON")
    stable.add_argument("--figure", help="write a PNG: eigenvalues and spectral radius (with --delay-margin: the "
                        "loop at rest against the delay, the margins marked)")
    stable.set_defaults(run=_stability)

    from .hil_commands import add_commands as add_hil_commands
    from .sweep_commands import add_commands as add_sweep_commands

    add_hil_commands(sub)
    add_sweep_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except ValueError as error:  # ParameterError, ConfigurationError and bad settings
        parser.exit(2, f"coflex {args.command}: error: {error}\n")
    except PlantError as error:
        print(f"coflex {args.command}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
