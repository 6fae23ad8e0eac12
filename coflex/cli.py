"""The ``coflex`` command: one subcommand per job."""

from __future__ import annotations

import argparse
import json
import sys

from plant import ParameterError, PlantError, default_parameters
from plant.modal import JOINT_CONDITIONS, modal_analysis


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
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except ParameterError as error:
        parser.exit(2, f"coflex {args.command}: error: {error}\n")
    except PlantError as error:
        print(f"coflex {args.command}: error: {error}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
