"""The sensor model: what the testbed's encoders, drives and gauges report (testbed.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from coflex.plant import ParameterError, SensorModel, Sensors, testbed

THETA = np.array([1.0911, 0.9575, 1.0930, -1.0997, -0.9421, 2.0418])
OMEGA = np.array([0.123456789, -0.5, 0.00004, 0.99999, -0.00006, 0.3])
STRAIN = np.array([3e-4, -2e-4, 1e-5, 0.0, -5e-6, 6e-4, 1e-6, -1e-6])


def test_exact_sensors_report_the_plants_signals_unchanged():
    sensors = Sensors(SensorModel.exact())
    theta, omega, strain = sensors.measure(17, THETA, OMEGA, STRAIN)
    np.testing.assert_array_equal(theta, THETA)
    np.testing.assert_array_equal(omega, OMEGA)
    np.testing.assert_array_equal(strain, STRAIN)
    np.testing.assert_array_equal(sensors.actuate([1.23456, -0.5]), [1.23456, -0.5])
    assert SensorModel.exact().is_exact and not SensorModel.testbed().is_exact


def test_encoders_count_whole_steps_and_the_drives_round_rates_and_torques():
    model = SensorModel.testbed(strain_noise_rms=0.0)
    theta, omega, _ = Sensors(model).measure(0, THETA, OMEGA, STRAIN)
    count = 2 * math.pi / testbed.ENCODER_COUNTS_PER_REV
    np.testing.assert_allclose(theta / count, np.round(theta / count), atol=1e-6)
    assert np.all(np.abs(theta - THETA) <= 0.5 * count + 1e-15)
    np.testing.assert_allclose(omega, [0.1235, -0.5, 0.0, 1.0, -0.0001, 0.3], atol=1e-15)
    np.testing.assert_allclose(Sensors(model).actuate([1.23456, -0.0004, 19.9996]), [1.235, -0.0, 20.0], atol=1e-15)


def test_gauge_noise_is_white_with_the_set_rms_and_no_offset():
    sensors = Sensors(SensorModel.testbed())
    noise = np.array([sensors.measure(k, THETA, OMEGA, STRAIN)[2] - STRAIN for k in range(20_000)])
    assert np.sqrt(np.mean(noise**2)) == pytest.approx(testbed.STRAIN_NOISE_RMS, rel=0.02)
    assert abs(noise.mean()) < 3 * testbed.STRAIN_NOISE_RMS / np.sqrt(noise.size)
    correlation = np.corrcoef(noise.T)
    assert np.abs(correlation - np.eye(8)).max() < 0.05  # gauges independent
    lagged = np.mean(noise[1:] * noise[:-1]) / np.mean(noise**2)
    assert abs(lagged) < 0.03  # samples independent


def test_the_noise_of_a_sample_depends_on_the_seed_and_the_sample_alone():
    """A rolled-back run measures the same noise again, in whatever order samples are taken."""
    first = Sensors(SensorModel.testbed(seed=3))
    forward = [first.measure(k, THETA, OMEGA, STRAIN)[2] for k in (5000, 3, 1023, 1024)]
    again = Sensors(SensorModel.testbed(seed=3))
    backward = [again.measure(k, THETA, OMEGA, STRAIN)[2] for k in (1024, 1023, 3, 5000)][::-1]
    for a, b in zip(forward, backward):
        np.testing.assert_array_equal(a, b)
    other = Sensors(SensorModel.testbed(seed=4)).measure(3, THETA, OMEGA, STRAIN)[2]
    assert np.all(other != forward[1])


def test_offsets_resolution_and_rate_noise_apply():
    model = SensorModel.exact().replace(strain_offset=tuple(range(8)), strain_resolution=1e-6, rate_noise_rms=0.01)
    _, omega, strain = Sensors(model).measure(0, THETA, OMEGA, STRAIN)
    np.testing.assert_allclose(strain, np.round((STRAIN + np.arange(8)) / 1e-6) * 1e-6, atol=1e-15)
    assert 0.0 < np.abs(omega - OMEGA).max() < 0.1


@pytest.mark.parametrize("changes, message", [
    ({"strain_noise_rms": -1e-6}, "strain_noise_rms = -1e-06: one finite value >= 0 or 8"),
    ({"rate_noise_rms": (0.1, 0.2)}, "rate_noise_rms = (0.1, 0.2): one finite value >= 0 or 6"),
    ({"rate_resolution": float("nan")}, "rate_resolution = nan"),
    ({"encoder_counts_per_rev": 1.5}, "encoder_counts_per_rev = 1.5: a whole number >= 0"),
    ({"strain_offset": (1.0, 2.0)}, "strain_offset = (1.0, 2.0): one finite value or eight"),
    ({"seed": -1}, "seed = -1: a whole number >= 0"),
])
def test_bad_sensor_parameters_are_named(changes, message):
    with pytest.raises(ParameterError, match=message.replace("(", r"\(").replace(")", r"\)")):
        SensorModel.testbed(**changes)


def test_per_channel_noise_has_each_channels_rms():
    """Eight gauges' noise RMS given one by one: over 20 000 samples each gauge's measured RMS
    equals its own, to the estimate's standard error (RMS / sqrt(2 n)), five of them."""
    rms = np.array([1e-7, 2e-7, 5e-7, 1e-6, 2e-6, 0.0, 3e-6, 1e-7])
    sensors = Sensors(SensorModel.exact().replace(strain_noise_rms=tuple(rms), seed=11))
    n = 20_000
    noise = np.array([sensors.measure(k, THETA, OMEGA, STRAIN)[2] - STRAIN for k in range(n)])
    measured = np.sqrt(np.mean(noise ** 2, axis=0))
    assert np.all(np.abs(measured - rms) <= 5 * rms / np.sqrt(2 * n) + 1e-18), (measured, rms)


def test_a_sensor_model_file_reads_back_exactly(tmp_path):
    model = SensorModel.testbed(strain_offset=tuple(1e-6 * np.arange(8)), strain_noise_rms=tuple(np.linspace(1e-7, 8e-7, 8)),
                                rate_noise_rms=2e-5, seed=3)
    path = model.write(tmp_path / "measured.toml", comment="dry run of the testbed\n2026-12-23")
    assert path.read_text().startswith("# dry run of the testbed\n# 2026-12-23\n[sensors]\n")
    assert SensorModel.load(path) == model
    (tmp_path / "partial.toml").write_text("strain_offset = 2e-6\n")
    assert SensorModel.load(tmp_path / "partial.toml") == SensorModel.testbed(strain_offset=2e-6)
    (tmp_path / "bad.toml").write_text("[sensors]\nstrain_gain = 1.0\n")
    with pytest.raises(ParameterError, match=r"unknown field\(s\) \['strain_gain'\]"):
        SensorModel.load(tmp_path / "bad.toml")
    (tmp_path / "bad.toml").write_text("[sensors]\nstrain_noise_rms = -1.0\n")
    with pytest.raises(ParameterError, match="bad.toml: invalid sensor model: strain_noise_rms = -1.0"):
        SensorModel.load(tmp_path / "bad.toml")


def test_the_compiled_measurement_equals_numpy_s_array_arithmetic_to_the_bit():
    """A second rendering of the sensor rules (numpy's array expressions, rounding half to
    even), against ``measure``'s compiled loop: the same bits on random signals, on angles
    exactly halfway between two encoder counts and on gauges halfway between two steps before
    their noise."""
    model = SensorModel.testbed(seed=5, strain_offset=2e-6, rate_noise_rms=0.002, strain_resolution=1e-7)
    sensors = Sensors(model)
    count = 2 * math.pi / model.encoder_counts_per_rev
    rng = np.random.default_rng(7)
    for k in range(400):
        theta, omega, strain = rng.normal(size=6), 0.3 * rng.normal(size=6), 1e-4 * rng.normal(size=8)
        if k % 2:  # halfway points
            theta = (np.round(theta / count) + 0.5) * count
            strain = (np.round(strain / model.strain_resolution) + 0.5) * model.strain_resolution
        drawn = sensors.noise(k)
        expected = (np.round(theta / count) * count,
                    np.round((omega + model.rate_noise_rms * drawn[:6]) / model.rate_resolution) * model.rate_resolution,
                    np.round((strain + model.strain_noise_rms * drawn[6:] + model.strain_offset)
                             / model.strain_resolution) * model.strain_resolution)
        for got, want in zip(sensors.measure(k, theta, omega, strain), expected):
            np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
    with pytest.raises(ParameterError, match=r"strain of shape \(7,\): expected \(8,\)"):
        sensors.measure(0, theta, omega, strain[:7])
    signals = np.concatenate((theta, omega, strain, rng.normal(size=8)))
    before = signals.copy()
    sensors.measure_signals(k, signals)  # in place on the plant's signal vector: its first 20 entries alone
    for got, want in zip((signals[0:6], signals[6:12], signals[12:20]), expected):
        np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))
    np.testing.assert_array_equal(signals[20:], before[20:])
    for bad in (np.zeros(19), np.zeros(56)[::2], np.zeros(28, dtype=np.float32)):
        with pytest.raises(ParameterError, match="expected a writable float64 vector of at least 20"):
            sensors.measure_signals(0, bad)
