"""The CAN protocol on its own: bus budget against textbook frame lengths, signal coding
against the DBC's scaling, the torque frames' CRC, bad values, fault specifications."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from coflex.hil import AdapterSettings, Fault, Protocol, ProtocolError, can_budget
from coflex.hil.budget import classic_frame_bits, fd_frame_bits
from coflex.plant.signals import ANGLES, RATES, STRAINS
from coflex.plant.testbed import ENCODER_COUNTS_PER_REV, TORQUE_LIMIT


@pytest.fixture(scope="module", params=["classic", "fd"])
def protocol(request):
    return Protocol.load(request.param)


def test_classic_frame_lengths_are_the_textbook_worst_cases():
    # Davis et al. (2007): 135 bits for 8 data bytes, 55 for none, 11-bit identifiers;
    # 160 bits for 8 bytes with a 29-bit identifier
    assert classic_frame_bits(8) == 135
    assert classic_frame_bits(0) == 55
    assert classic_frame_bits(8, extended=True) == 160
    # "about 7400 worst-case 8-byte frames per second" at 1 Mbit/s
    assert 7400 == pytest.approx(1e6 / classic_frame_bits(8), abs=10)


def test_fd_frame_at_one_bit_rate_is_longer_than_the_classic_frame():
    # same payload, no rate switch: FD adds FDF/res/BRS/ESI, the stuff count and a longer CRC
    for n in range(9):
        nominal, data = fd_frame_bits(n)
        assert nominal + data > classic_frame_bits(n)
    with pytest.raises(ValueError, match="13"):
        fd_frame_bits(13)


def test_default_configuration_fits_500_hz_under_60_percent_but_not_1_khz():
    classic = Protocol.load("classic")
    at_500 = can_budget(classic, 500, 1e6)
    assert at_500.frames_per_cycle == 9
    assert at_500.load < 0.60
    assert can_budget(classic, 1000, 1e6).load > 1.0
    # the FD variant carries the same signals at 1 kHz
    fd = can_budget(Protocol.load("fd"), 1000, 1e6, data_bitrate=5e6)
    assert fd.load < 0.60


def test_every_controller_signal_is_in_one_per_cycle_frame(protocol):
    names = [s.name for s in ANGLES + RATES + STRAINS] + [f"tau_{n}" for n in range(1, 7)]
    for name in names:
        message = protocol.signal_message[name]
        assert protocol.send_type(message) == "per_cycle"
    # every signal has a unit, a scale and a range
    for message in protocol.per_cycle:
        for signal in message.signals:
            assert signal.minimum is not None and signal.maximum is not None, signal.name
            if signal.name.startswith(("tau_", "theta_", "omega_")):
                assert signal.unit, signal.name


def test_encoder_resolution_is_the_testbed_encoder(protocol):
    signal = protocol.signal_message["theta_1"].get_signal_by_name("theta_1")
    assert signal.scale == pytest.approx(2 * math.pi / ENCODER_COUNTS_PER_REV, rel=1e-15)


def test_values_round_trip_within_half_a_step(protocol):
    rng = np.random.default_rng(7)
    for message in protocol.per_cycle:
        signals = [s for s in message.signals if s.name not in ("cycle_counter", "checksum")]
        values = {s.name: rng.uniform(s.minimum, s.maximum) if s.length > 1 else float(rng.integers(0, 2))
                  for s in signals}
        data = protocol.encode(message, values, counter=300)
        decoded = message.decode(data, decode_choices=False)
        for s in signals:
            assert abs(decoded[s.name] - values[s.name]) <= 0.5 * s.scale * (1 + 1e-9), s.name
        assert decoded["cycle_counter"] == 300 % protocol.counter_modulus(message)


def test_out_of_range_values_are_clamped_before_encoding_and_reported():
    protocol = Protocol.load("classic")
    message = protocol.message("TORQUE_ARM1")
    clamped = []
    data = protocol.encode(message, {"tau_1": 35.0, "tau_2": -1e9, "tau_3": 1.5}, counter=1, clamped=clamped)
    decoded = message.decode(data)
    assert decoded["tau_1"] == pytest.approx(TORQUE_LIMIT)
    assert decoded["tau_2"] == pytest.approx(-TORQUE_LIMIT)
    assert decoded["tau_3"] == pytest.approx(1.5)
    assert [(c.signal, c.value) for c in clamped] == [("tau_1", 35.0), ("tau_2", -1e9)]


def test_non_finite_and_missing_values_are_refused_with_their_names():
    protocol = Protocol.load("classic")
    message = protocol.message("TORQUE_ARM2")
    with pytest.raises(ProtocolError, match=r"TORQUE_ARM2.tau_5 = nan"):
        protocol.encode(message, {"tau_4": 0.0, "tau_5": float("nan"), "tau_6": 0.0}, counter=0)
    with pytest.raises(ProtocolError, match="tau_6"):
        protocol.encode(message, {"tau_4": 0.0, "tau_5": 0.0}, counter=0)


def test_decoded_values_beyond_the_range_are_named():
    protocol = Protocol.load("classic")
    message = protocol.message("RATE_ARM1")
    data = message.encode({"omega_1": 3.2, "omega_2": 0.0, "omega_3": 0.0, "cycle_counter": 0, "enabled": 1,
                           "fault": 0}, strict=False)
    bad = protocol.out_of_range(message, message.decode(data, decode_choices=False))
    assert len(bad) == 1 and "RATE_ARM1.omega_1 = 3.2" in bad[0] and "[-3, 3]" in bad[0]


def test_torque_checksum_detects_every_burst_of_up_to_eight_bits(protocol):
    # any CRC of degree 8 with a non-zero constant term detects all bursts of length <= 8
    for message in protocol.torque_messages:
        values = {s.name: 1.234 * (i + 1) for i, s in enumerate(message.signals) if s.name.startswith("tau_")}
        data = bytearray(protocol.encode(message, values, counter=77))
        assert protocol.checksum_ok(message.frame_id, data)
        bits = 8 * len(data)
        for start, length in itertools.product(range(bits), range(1, 9)):
            if start + length > bits:
                continue
            corrupted = bytearray(data)
            for b in {start, start + length - 1}:  # a burst: its first and last bits flipped
                corrupted[b // 8] ^= 1 << (b % 8)
            assert not protocol.checksum_ok(message.frame_id, corrupted), (start, length)
        # the same data under another identifier is not accepted either
        assert not protocol.checksum_ok(message.frame_id + 1, data)


def test_table_driven_crc_is_crccheck_sae_j1850():
    # crccheck's bitwise CRC-8 SAE J1850 as the second implementation, and the catalogue's
    # check value (reveng: CRC-8/SAE-J1850 of "123456789" is 0x4B)
    from coflex.hil.protocol import crc8_sae_j1850
    from crccheck.crc import Crc8SaeJ1850

    assert crc8_sae_j1850(b"123456789") == 0x4B == Crc8SaeJ1850.calc(b"123456789")
    rng = np.random.default_rng(7)
    for length in range(66):
        for _ in range(20):
            data = rng.integers(0, 256, length, dtype=np.uint8).tobytes()
            assert crc8_sae_j1850(data) == Crc8SaeJ1850.calc(data), data.hex()


def test_a_dbc_without_the_controller_signals_is_refused(tmp_path):
    text = Protocol.load("classic").path.read_text().replace("strain_8", "strain_9")
    (tmp_path / "bad.dbc").write_text(text)
    with pytest.raises(ProtocolError, match="strain_8"):
        Protocol.load(tmp_path / "bad.dbc")
    with pytest.raises(ProtocolError, match="classic"):
        Protocol.load("no-such-protocol")


def test_fault_specifications_parse_and_bad_ones_say_what_is_allowed():
    fault = Fault.parse("drop:ENCODER_ARM1@100+5")
    assert (fault.kind, fault.target, fault.start, fault.cycles) == ("drop", "ENCODER_ARM1", 100, 5)
    assert fault.active(100) and fault.active(104) and not fault.active(105) and not fault.active(99)
    assert Fault.parse("delay:STRAIN_ARM2=0.05@200").delay == 0.05
    assert Fault.parse("silent@7").cycles is None
    with pytest.raises(ValueError, match="expected one of"):
        Fault.parse("explode:SYNC@1")
    with pytest.raises(ValueError, match="needs a target"):
        Fault("drop")


def test_adapter_settings_refuse_bad_values_with_the_allowed_range():
    with pytest.raises(ValueError, match="torque_limit = 25"):
        AdapterSettings(torque_limit=25.0)
    with pytest.raises(ValueError, match="period = 0"):
        AdapterSettings(period=0.0)
    with pytest.raises(ValueError, match="shorter than the period"):
        AdapterSettings(deadline=0.003)
    with pytest.raises(ValueError, match="clock"):
        AdapterSettings(clock="wall")
