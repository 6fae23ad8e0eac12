"""The testbed's sensors as a seeded model: encoders, the drives' joint rates, strain gauges.

The paper's simulations assume exact signals; the testbed quantizes its encoders, reports
joint rates at a finite resolution and has noisy strain gauges (testbed.md, "Sensor
imperfections for the testbed setting"). :class:`SensorModel` holds those imperfections,
each a parameter; :class:`Sensors` applies them to the plant's exact signals, sample by
sample. The direct closed loop, ``Plant.fmu`` and the drive emulator all use it, so the
three see the same signals for the same seed.

The noise of sample k is a function of (seed, k) alone (drawn in blocks from a generator
seeded with both), not of a generator's running state: a run rolled back and repeated, or
an FMU whose state was restored, measures exactly the same noise again.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

from . import testbed
from .errors import ParameterError
from .jit import vector_problem, writable_vector

_BLOCK = 1024  # samples per block of drawn noise
_CHANNELS = 6 + 8  # joint-rate noise, then strain noise
SENSED = 20  # the signals the sensors change: encoder angles, joint rates, gauges (the plant's first 20)
# Sensors._settings: the rates' noise (6), the gauges' noise (8), their offsets (8), then the
# encoders' count, the rates' and the gauges' resolutions
_RATE_NOISE, _STRAIN_NOISE, _OFFSET, _ANGLE_STEP, _RATE_RESOLUTION, _STRAIN_RESOLUTION = 0, 6, 14, 22, 23, 24


@dataclass(frozen=True)
class SensorModel:
    """Sensor imperfections; the defaults are testbed.md's (``exact()``: the paper's setting).

    ``encoder_counts_per_rev``: encoder angles are rounded to whole counts (0: exact).
    ``rate_resolution`` (rad/s): joint rates are rounded to it (0: exact), after adding
    white noise of ``rate_noise_rms`` (one value, or six). ``strain_noise_rms``: white noise
    on the gauges, per sample (one value, or eight); ``strain_offset``: a constant added to
    every gauge (one value, or eight);
    ``strain_resolution``: gauges rounded to it (0: exact). ``torque_resolution`` (N m): the
    drives apply torques rounded to it (0: exact). ``seed`` selects the noise.
    """

    encoder_counts_per_rev: int = testbed.ENCODER_COUNTS_PER_REV
    rate_resolution: float = testbed.JOINT_RATE_RESOLUTION
    rate_noise_rms: float | tuple[float, ...] = 0.0
    strain_noise_rms: float | tuple[float, ...] = testbed.STRAIN_NOISE_RMS
    strain_offset: float | tuple[float, ...] = 0.0
    strain_resolution: float = 0.0
    torque_resolution: float = testbed.TORQUE_RESOLUTION
    seed: int = 0

    def __post_init__(self) -> None:
        problems = []
        counts = self.encoder_counts_per_rev
        if not (isinstance(counts, (int, np.integer)) and not isinstance(counts, bool) and counts >= 0):
            problems.append(f"encoder_counts_per_rev = {counts!r}: a whole number >= 0 (0: exact angles)")
        for name in ("rate_resolution", "strain_resolution", "torque_resolution"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                problems.append(f"{name} = {value!r}: must be a finite number >= 0")
        for name, channels in (("rate_noise_rms", 6), ("strain_noise_rms", 8)):
            value = getattr(self, name)
            try:
                rms = np.atleast_1d(np.asarray(value, dtype=float))
            except (TypeError, ValueError):
                rms = np.array([np.nan])
            if isinstance(value, bool) or rms.shape not in ((1,), (channels,)) or not (np.isfinite(rms).all()
                                                                                         and (rms >= 0).all()):
                problems.append(f"{name} = {value!r}: one finite value >= 0 or {channels}")
        offset = np.atleast_1d(np.asarray(self.strain_offset, dtype=float))
        if offset.shape not in ((1,), (8,)) or not np.isfinite(offset).all():
            problems.append(f"strain_offset = {self.strain_offset!r}: one finite value or eight")
        if not (isinstance(self.seed, (int, np.integer)) and not isinstance(self.seed, bool) and self.seed >= 0):
            problems.append(f"seed = {self.seed!r}: a whole number >= 0")
        if problems:
            raise ParameterError("invalid sensor model: " + "; ".join(problems))

    @classmethod
    def testbed(cls, **changes) -> SensorModel:
        """testbed.md's sensor imperfections (the defaults), with ``changes``."""
        return cls(**changes)

    @classmethod
    def exact(cls) -> SensorModel:
        """Exact signals: the paper's simulation setting."""
        return cls(encoder_counts_per_rev=0, rate_resolution=0.0, strain_noise_rms=0.0, torque_resolution=0.0)

    @property
    def is_exact(self) -> bool:
        return self == replace(SensorModel.exact(), seed=self.seed)

    def replace(self, **changes) -> SensorModel:
        return replace(self, **changes)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def load(cls, path: str | Path) -> SensorModel:
        """A sensor model from a TOML file of its fields (those missing keep testbed.md's), as
        :meth:`write` writes it (a HIL dry run's measured offsets and noise, say)."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as error:
            raise ParameterError(f"sensor model file {path}: {error}") from error
        data = data.get("sensors", data)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ParameterError(f"sensor model file {path}: unknown field(s) {unknown}: expected any of {sorted(known)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        try:
            return cls(**values)
        except ParameterError as error:
            raise ParameterError(f"sensor model file {path}: {error}") from error

    def write(self, path: str | Path, comment: str = "") -> Path:
        """This model as a TOML file that :meth:`load` reads back exactly (floats in repr)."""
        def text(value):
            if isinstance(value, (tuple, list, np.ndarray)):
                return "[" + ", ".join(repr(float(v)) for v in value) + "]"
            return repr(int(value)) if isinstance(value, (int, np.integer)) and not isinstance(value, bool) \
                else repr(float(value))
        lines = [f"# {line}" for line in comment.splitlines()] + ["[sensors]"]
        lines += [f"{name} = {text(value)}" for name, value in self.as_dict().items()]
        path = Path(path)
        path.write_text("\n".join(lines) + "\n")
        return path


class Sensors:
    """The sensor model applied to exact signals; sample ``k`` is the k-th control sample."""

    def __init__(self, model: SensorModel | None = None):
        self.model = SensorModel() if model is None else model
        m = self.model
        # _sense's settings (the layout beside it): noise levels, the gauges' offsets, the resolutions
        self._settings = np.concatenate((
            np.broadcast_to(np.asarray(m.rate_noise_rms, dtype=float), (6,)),
            np.broadcast_to(np.asarray(m.strain_noise_rms, dtype=float), (8,)),
            np.broadcast_to(np.asarray(m.strain_offset, dtype=float), (8,)),
            [2.0 * math.pi / m.encoder_counts_per_rev if m.encoder_counts_per_rev else 0.0,
             float(m.rate_resolution), float(m.strain_resolution)]))
        self._noisy = bool(self._settings[_RATE_NOISE:_OFFSET].any())
        self._torque_step = float(m.torque_resolution)
        self._block_index = -1
        self._block = np.zeros((_BLOCK, _CHANNELS))
        self._no_noise = np.zeros(_CHANNELS)

    def noise(self, sample: int) -> np.ndarray:
        """Standard normal numbers of sample ``sample``: 6 for the joint rates, then 8 for the gauges."""
        if sample < 0:
            raise ParameterError(f"sample = {sample}: sample indices start at 0")
        block, row = divmod(int(sample), _BLOCK)
        if block != self._block_index:
            generator = np.random.Generator(np.random.PCG64([self.model.seed, block]))
            self._block = generator.standard_normal((_BLOCK, _CHANNELS))
            self._block_index = block
        return self._block[row]

    def measure(self, sample: int, theta, omega, strain) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Encoder angles, joint rates and gauges as the testbed's sensors report them (views of
        one new array)."""
        out = np.empty(SENSED)
        out[0:6] = _signal(theta, 6, "theta")
        out[6:12] = _signal(omega, 6, "omega")
        out[12:20] = _signal(strain, 8, "strain")
        self.measure_signals(sample, out)
        return out[0:6], out[6:12], out[12:20]

    def measure_signals(self, sample: int, signals: np.ndarray) -> None:
        """:meth:`measure` in place on the first :data:`SENSED` entries of a float64 vector in the
        plant's signal layout (theta, omega, strain: ``Plant.signals``), in one compiled call."""
        if not writable_vector(signals, SENSED, at_least=True):
            raise ParameterError(vector_problem(signals, SENSED, "signals", at_least=True))
        _sense(signals, self.noise(sample) if self._noisy else self._no_noise, self._noisy, self._settings)

    def actuate(self, tau, out: np.ndarray | None = None) -> np.ndarray:
        """Joint torques as the drives apply them (a new array, or into ``out``, float64 of their size)."""
        if out is None:
            out = np.array(tau, dtype=float)
        else:
            out[:] = tau
        if self._torque_step:
            _round_to(out, self._torque_step)
        return out


def _signal(value, size: int, name: str) -> np.ndarray:
    array = np.ascontiguousarray(value, dtype=np.float64)
    if array.shape != (size,):
        raise ParameterError(f"{name} of shape {array.shape}: expected ({size},)")
    return array


@njit(cache=True)
def _sense(signals, drawn, noisy, settings):
    """:meth:`Sensors.measure_signals`' arithmetic in place on ``signals`` (theta, omega, strain;
    ``settings`` as ``Sensors._settings``), each value by the operations numpy's array
    expressions used (noise, rounding half to even, offset), so the results are the same to the bit."""
    angle_step = settings[_ANGLE_STEP]
    rate_resolution = settings[_RATE_RESOLUTION]
    strain_resolution = settings[_STRAIN_RESOLUTION]
    for j in range(6):
        angle = signals[j]
        if angle_step != 0.0:
            angle = np.rint(angle / angle_step) * angle_step
        signals[j] = angle
        rate = signals[6 + j]
        if noisy:
            rate = rate + settings[_RATE_NOISE + j] * drawn[j]
        if rate_resolution != 0.0:
            rate = np.rint(rate / rate_resolution) * rate_resolution
        signals[6 + j] = rate
    for g in range(8):
        value = signals[12 + g]
        if noisy:
            value = value + settings[_STRAIN_NOISE + g] * drawn[6 + g]
        value = value + settings[_OFFSET + g]
        if strain_resolution != 0.0:
            value = np.rint(value / strain_resolution) * strain_resolution
        signals[12 + g] = value


@njit(cache=True)
def _round_to(values, step):
    """``values`` rounded (half to even) to multiples of ``step``, in place: numpy's rint(values / step) * step."""
    for j in range(values.shape[0]):
        values[j] = np.rint(values[j] / step) * step


__all__ = ["SensorModel", "Sensors"]
