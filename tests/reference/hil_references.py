"""The HIL tests' reference paths, which need no bus: the bus-rounded direct loops and the
exact co-simulation. The vcan guest is busy with the CAN side beside the host's tests, so
``tests.vcan_warmup`` computes these on the host first (``write_all``) and the tests in the
guest load them from ``$COFLEX_REFERENCE_DIR``; anywhere else :func:`reference` computes them."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

SCENARIO_CYCLES = round(22.0 / 0.002) + 1  # the whole adaptive scenario at 500 Hz
FD_CYCLES = 1001  # 1 s at 1 kHz; the whole 22 s at 1 kHz without the bus: tests/test_bus_rounding.py


def _classic_testbed_sensors() -> np.ndarray:
    from coflex.hil import Protocol
    from coflex.plant import SensorModel

    from coflex.closed_loop import scenario_config
    from tests.reference.bus_rounding import rounded_loop

    config = scenario_config("adaptive", implementation="compiled")
    return rounded_loop(Protocol.load("classic"), config, SCENARIO_CYCLES, sensors=SensorModel.testbed())


def _fd_rounded() -> np.ndarray:
    from coflex.hil import Protocol

    from coflex.closed_loop import scenario_config
    from tests.reference.bus_rounding import rounded_loop

    return rounded_loop(Protocol.load("fd"), scenario_config("adaptive", sample_period=0.001), FD_CYCLES)


def _fd_exact() -> np.ndarray:
    from coflex.closed_loop import run_closed_loop, scenario_config

    config = scenario_config("adaptive", sample_period=0.001)
    return run_closed_loop(config, stop_time=(FD_CYCLES - 1) * 0.001).payload_pose


#: The whole 22 s over CiA 402 in the guest, each scenario at a reduced rate: (period, samples).
#: The fixed-gain loop tracks at 100 Hz as at 500 Hz (15.56 against 15.52 mm RMS with the
#: bus's rounding); the adaptive one diverges at 100 Hz and tracks from 125 Hz on (3.73 mm
#: RMS, 3.67 at 500 Hz), so it runs at 200 Hz. Both paths stay within 0.5 mm of the 500 Hz ones:
#: tests/test_cia402_link.py::test_the_guests_reduced_rate_keeps_the_500_hz_path.
CIA402_GUEST_RUNS = {"fixed": (0.01, round(22.0 / 0.01) + 1), "adaptive": (0.005, round(22.0 / 0.005) + 1)}


def _cia402(scenario: str):
    from tests.reference.bus_rounding import cia402_loop

    return lambda: cia402_loop(scenario, CIA402_GUEST_RUNS[scenario][1], CIA402_GUEST_RUNS[scenario][0])


REFERENCES = {
    "classic_500hz_testbed_sensors": _classic_testbed_sensors,
    "fd_1khz_rounded": _fd_rounded,
    "fd_1khz_exact": _fd_exact,
    **{f"cia402_{scenario}_guest": _cia402(scenario) for scenario in CIA402_GUEST_RUNS},
}


def reference(name: str) -> np.ndarray:
    """The payload poses of reference ``name``: loaded where the warmup wrote them, else computed."""
    directory = os.environ.get("COFLEX_REFERENCE_DIR")
    if directory and (Path(directory) / f"{name}.npy").exists():
        return np.load(Path(directory) / f"{name}.npy")
    return REFERENCES[name]()


def write_all(directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    for name, compute in REFERENCES.items():
        np.save(directory / f"{name}.npy", compute())
