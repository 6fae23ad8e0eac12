"""Run the strict device set on real python-can buses until interrupted.

    python -m tests.strict_drives [--bus FILE] [--interface socketcan] [--channel NAME=CHANNEL ...]
                                  [--period 0.002] [--sensors exact|testbed]

Default bus description: strict_testbed.toml beside this file (arm1 = vcan0, arm2 = vcan1).
Point the master at the same file: ``coflex hil --protocol cia402 --bus FILE ...``.
"""

from __future__ import annotations

import argparse
import sys
import time

import can

from . import TWO_BUSES
from .device_set import StrictDriveSet, load_layout


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.strict_drives",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--bus", default=str(TWO_BUSES), help="bus description TOML")
    parser.add_argument("--interface", default="socketcan", help="python-can interface")
    parser.add_argument("--channel", action="append", default=[], metavar="NAME=CHANNEL",
                        help="override a bus's channel")
    parser.add_argument("--period", type=float, default=0.002)
    parser.add_argument("--sensors", choices=("exact", "testbed"), default="exact")
    args = parser.parse_args(argv)
    layout = load_layout(args.bus)
    channels = {name: bus["channel"] for name, bus in layout.buses.items()}
    for item in args.channel:
        name, _, channel = item.partition("=")
        if name not in channels or not channel:
            parser.error(f"--channel {item}: expected NAME=CHANNEL with NAME one of {sorted(channels)}")
        channels[name] = channel
    from coflex.plant import SensorModel

    model = SensorModel.exact() if args.sensors == "exact" else SensorModel.testbed()
    buses = {name: can.Bus(interface=args.interface, channel=channel) for name, channel in channels.items()}
    devices = StrictDriveSet(layout, buses, sensor_model=model, period=args.period)
    devices.start()
    print(f"strict device set on {channels} ({args.interface}); Ctrl-C stops", flush=True)
    try:
        while True:
            time.sleep(5.0)
            states = {n: (devices.nmt_state(n), devices.cia402_state(n)) for n in sorted(devices.nodes)}
            print(f"samples {devices.samples}: {states}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        devices.stop()
        for bus in buses.values():
            bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
