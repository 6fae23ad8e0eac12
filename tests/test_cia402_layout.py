"""The CiA 402 link's static parts against the standards: the device state machine (CiA 402's
table of states and transitions), the bus description's checks, the EDS files (read back by
the canopen library's own parser) and the bus budget against textbook frame lengths."""

from __future__ import annotations

import math

import canopen
import pytest
from coflex.hil.budget import classic_frame_bits
from coflex.hil.cia402 import eds, profile
from coflex.hil.cia402.budget import cia402_budget
from coflex.hil.cia402.description import DEFAULT, BusDescription, BusDescriptionError
from coflex.hil.cia402.profile import Command, State, command_of, next_state, state_of, statusword

# CiA 402, statusword patterns of the device states (x = any): bits 6 5 3 2 1 0
STATUS_PATTERNS = {
    State.NOT_READY_TO_SWITCH_ON: "0x0000", State.SWITCH_ON_DISABLED: "1x0000",
    State.READY_TO_SWITCH_ON: "010001", State.SWITCHED_ON: "010011", State.OPERATION_ENABLED: "010111",
    State.QUICK_STOP_ACTIVE: "000111", State.FAULT_REACTION_ACTIVE: "0x1111", State.FAULT: "0x1000",
}


@pytest.mark.parametrize("state", list(State))
def test_each_states_statusword_reads_back_as_that_state_and_matches_the_standards_pattern(state):
    word = statusword(state)
    assert state_of(word) is state
    bits = [(word >> b) & 1 for b in (6, 5, 3, 2, 1, 0)]
    for bit, pattern in zip(bits, STATUS_PATTERNS[state]):
        assert pattern == "x" or int(pattern) == bit, (state, hex(word))


def test_the_enable_sequence_walks_a_drive_to_operation_enabled_and_every_stop_path_leaves_it():
    state = State.SWITCH_ON_DISABLED
    visited = []
    for command in profile.ENABLE_SEQUENCE:
        state = next_state(state, command)
        visited.append(state)
    assert visited == [State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED]
    assert next_state(State.OPERATION_ENABLED, Command.QUICK_STOP) is State.QUICK_STOP_ACTIVE
    assert profile.after_quick_stop(State.QUICK_STOP_ACTIVE) is State.SWITCH_ON_DISABLED
    assert next_state(State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE) is State.SWITCH_ON_DISABLED
    assert next_state(State.OPERATION_ENABLED, Command.SHUTDOWN) is State.READY_TO_SWITCH_ON
    # a fault holds until a fault reset; a command out of turn changes nothing
    assert next_state(State.FAULT, Command.ENABLE_OPERATION) is State.FAULT
    assert next_state(State.FAULT, Command.FAULT_RESET) is State.SWITCH_ON_DISABLED
    assert next_state(State.SWITCH_ON_DISABLED, Command.ENABLE_OPERATION) is State.SWITCH_ON_DISABLED


def test_a_controlword_received_again_moves_a_drive_no_further():
    """The emulator acts on a drive's controlword only when the word or the drive's state has
    changed since (hil/cia402/emulator.py); that is the state machine itself only if each
    transition, quick stop's completion included, lands where the same word leaves it. (Its
    quick stop completes at once, so a drive there is never in quick stop active.)"""
    for state in set(State) - {State.QUICK_STOP_ACTIVE}:
        for word in range(0x100):
            once = profile.after_quick_stop(next_state(state, word))
            assert profile.after_quick_stop(next_state(once, word)) is once, (state, hex(word))


@pytest.mark.parametrize("word, command", [(0x06, Command.SHUTDOWN), (0x0E, Command.SHUTDOWN),
                                           (0x07, Command.SWITCH_ON), (0x0F, Command.ENABLE_OPERATION),
                                           (0x00, Command.DISABLE_VOLTAGE), (0x0D, Command.DISABLE_VOLTAGE),
                                           (0x02, Command.QUICK_STOP), (0x0B, Command.QUICK_STOP),
                                           (0x80, Command.FAULT_RESET), (0x8F, Command.FAULT_RESET)])
def test_controlwords_decode_as_the_standards_command_table(word, command):
    assert command_of(word) is command


def test_the_testbeds_description_has_six_drives_and_the_amplifier_on_two_buses():
    description = BusDescription.load()
    assert [d.node_id for d in description.drives] == [1, 2, 3, 4, 5, 6]
    assert [d.bus for d in description.drives] == ["arm1"] * 3 + ["arm2"] * 3
    assert description.amplifier.node_id == 7 and description.amplifier.bus == "arm2"
    drive = description.drives[0]
    # testbed.md: 2^20 counts per revolution, torques at 1e-3 N m (per mille of 1 N m)
    assert drive.radians_per_count == pytest.approx(2 * math.pi / 2**20)
    assert drive.newton_metres_per_unit == pytest.approx(1e-3)


def test_a_bad_description_names_every_problem(tmp_path):
    text = DEFAULT.read_text().replace('id = 2\n', 'id = 1\n').replace('role = "joint 6"', 'role = "joint 9"')
    text = text.replace("rated_torque_mNm = 1000", "rated_torque_mNm = 0").replace('bus = "arm2"\neds', 'bus = "arm3"\neds')
    bad = tmp_path / "bus.toml"
    bad.write_text(text)
    for name in ("drive.eds", "amplifier.eds"):
        (tmp_path / name).write_text((DEFAULT.parent / name).read_text())
    with pytest.raises(BusDescriptionError) as info:
        BusDescription.load(bad)
    message = str(info.value)
    for expected in ("nodes[2].id = 1: nodes[1] has it on bus arm1 already", "nodes[6].role = 'joint 9'",
                     "rated_torque_mNm = 0: whole mN m >= 1", "nodes[7].bus = 'arm3'", "no drive for joints [6]"):
        assert expected in message, message


def test_the_shipped_eds_files_are_what_the_generator_writes_and_parse_with_canopen(tmp_path):
    eds.main(str(tmp_path))
    for name in ("drive.eds", "amplifier.eds"):
        assert (tmp_path / name).read_text() == (DEFAULT.parent / name).read_text(), name
    drive = canopen.import_od(str(DEFAULT.parent / "drive.eds"), node_id=5)
    assert drive[profile.TARGET_TORQUE].data_type == canopen.objectdictionary.INTEGER16
    assert drive[profile.POSITION_ACTUAL].pdo_mappable and drive[profile.VELOCITY_ACTUAL].pdo_mappable
    assert drive[profile.TPDO_COMMUNICATION][1].default == 0x185  # $NODEID + 0x180
    amplifier = canopen.import_od(str(DEFAULT.parent / "amplifier.eds"), node_id=7)
    assert [amplifier[profile.ANALOG_INPUT_16][k].data_type for k in range(1, 9)] == [canopen.objectdictionary.INTEGER16] * 8


def _bits(data_bytes: int) -> int:
    """Textbook worst case of a classic CAN 2.0A frame: 47 fixed bits (with the 3-bit
    interframe space) + 8 per data byte + stuff bits, floor((34 + 8 s - 1) / 4)."""
    return {0: 55, 1: 65, 2: 75, 4: 95, 8: 135}[data_bytes]


def test_the_budget_counts_the_layout_at_textbook_frame_lengths():
    assert all(classic_frame_bits(s) == _bits(s) for s in (0, 1, 2, 4, 8))
    budgets = cia402_budget(BusDescription.load(), 500.0)
    arm1 = 500 * (_bits(0) + 3 * (_bits(4) + _bits(8) + _bits(4))) + 65 * (3 * 20 + 20)
    arm2 = 500 * (_bits(0) + 3 * (_bits(4) + _bits(8) + _bits(4)) + 2 * _bits(8)) + 65 * (4 * 20 + 20)
    assert budgets["arm1"].load == pytest.approx(arm1 / 1e6)
    assert budgets["arm2"].load == pytest.approx(arm2 / 1e6)
    assert budgets["arm1"].frames_per_cycle == 10 and budgets["arm2"].frames_per_cycle == 12


def test_one_bus_for_the_whole_testbed_does_not_fit_at_500_hz(tmp_path):
    text = DEFAULT.read_text().replace('bus = "arm2"', 'bus = "arm1"')
    one = tmp_path / "one.toml"
    one.write_text(text)
    for name in ("drive.eds", "amplifier.eds"):
        (tmp_path / name).write_text((DEFAULT.parent / name).read_text())
    load = cia402_budget(BusDescription.load(one), 500.0)["arm1"].load
    expected = (500 * (_bits(0) + 6 * (_bits(4) + _bits(8) + _bits(4)) + 2 * _bits(8)) + 65 * (7 * 20 + 20)) / 1e6
    assert load == pytest.approx(expected) and load > 1.0  # about 114 %: impossible
