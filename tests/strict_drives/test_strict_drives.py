"""The strict device set against CiA 301 / 402 / 401, through a tiny raw-frame client written here
(neither the canopen library nor coflex's master)."""

from __future__ import annotations

import itertools
import math
import struct
import threading
import time
import types

import can
import numpy as np
import pytest
from coflex.plant import Plant, SensorModel, Sensors, default_parameters

from tests.strict_drives import ONE_BUS, TWO_BUSES, LayoutError, StrictDriveSet, eds_gen, load_layout

MASTER = 0x7D  # the node id our test master's heartbeat uses
CPR, VEL_UNIT, RATED, STRAIN_UNIT = 262144, 1e-3, 2000, 5e-8
_channels = itertools.count()


class Abort(Exception):
    def __init__(self, code):
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class Client:
    """A minimal CANopen master on one virtual bus: NMT, SYNC, SDO client, a frame log."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.frames: list[can.Message] = []
        self._cond = threading.Condition()
        self._running = True
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self):
        while self._running:
            message = self.bus.recv(timeout=0.01)
            if message is not None:
                with self._cond:
                    self.frames.append(message)
                    self._cond.notify_all()

    def close(self):
        self._running = False
        self._thread.join()
        self.bus.shutdown()

    def mark(self) -> int:
        with self._cond:
            return len(self.frames)

    def wait(self, can_id: int, since: int, timeout: float = 1.0, predicate=None) -> can.Message | None:
        deadline = time.monotonic() + timeout
        with self._cond:
            position = since
            while True:
                while position < len(self.frames):
                    message = self.frames[position]
                    position += 1
                    if message.arbitration_id == can_id and (predicate is None or predicate(message)):
                        return message
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def seen(self, can_id: int, since: int = 0) -> list[can.Message]:
        with self._cond:
            return [m for m in self.frames[since:] if m.arbitration_id == can_id]

    def send(self, can_id: int, data: bytes = b""):
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

    def nmt(self, command: int, node: int = 0):
        self.send(0x000, bytes([command, node]))

    def sync(self):
        self.send(0x080)

    def _request(self, node: int, data: bytes) -> bytes:
        start = self.mark()
        self.send(0x600 + node, data.ljust(8, b"\x00"))
        reply = self.wait(0x580 + node, start)
        assert reply is not None, f"no SDO reply from node {node}"
        reply = bytes(reply.data)
        if reply[0] == 0x80:
            raise Abort(struct.unpack_from("<I", reply, 4)[0])
        return reply

    def upload(self, node: int, index: int, sub: int = 0) -> bytes:
        reply = self._request(node, struct.pack("<BHB", 0x40, index, sub))
        assert reply[0] >> 5 == 2 and struct.unpack_from("<HB", reply, 1) == (index, sub)
        if reply[0] & 0x02:  # expedited
            unused = (reply[0] >> 2) & 0x03 if reply[0] & 0x01 else 0
            return reply[4:8 - unused]
        size = struct.unpack_from("<I", reply, 4)[0]
        data, toggle = b"", 0
        while True:
            segment = self._request(node, bytes([0x60 | toggle << 4]))
            assert segment[0] >> 5 == 0 and (segment[0] >> 4) & 1 == toggle
            data += segment[1:8 - ((segment[0] >> 1) & 0x07)]
            if segment[0] & 0x01:
                break
            toggle ^= 1
        assert len(data) == size
        return data

    def download(self, node: int, index: int, sub: int, data: bytes, segmented: bool = False):
        if len(data) <= 4 and not segmented:
            reply = self._request(node, struct.pack("<BHB", 0x23 | (4 - len(data)) << 2, index, sub) + data)
            assert reply[0] == 0x60
            return
        reply = self._request(node, struct.pack("<BHBI", 0x21, index, sub, len(data)))
        assert reply[0] == 0x60
        toggle = 0
        for start in range(0, len(data), 7):
            chunk = data[start:start + 7]
            last = start + 7 >= len(data)
            reply = self._request(node, bytes([toggle << 4 | (7 - len(chunk)) << 1 | int(last)]) + chunk)
            assert reply[0] == 0x20 | toggle << 4
            toggle ^= 1

    def read(self, node: int, index: int, sub: int = 0, fmt: str = "<I") -> int:
        return struct.unpack(fmt, self.upload(node, index, sub))[0]

    def write(self, node: int, index: int, sub: int, value: int, fmt: str):
        self.download(node, index, sub, struct.pack(fmt, value))

    def abort_of(self, call, *args) -> int | None:
        try:
            call(*args)
        except Abort as abort:
            return abort.code
        return None

    def map_pdo(self, node: int, comm: int, cob_id: int, entries: list[int], transmission: int):
        """CiA 301's procedure: invalidate, sub 0 = 0, entries, sub 0 = n, transmission type, valid."""
        self.write(node, comm, 1, cob_id | 0x80000000, "<I")
        mapping = comm + 0x200
        self.write(node, mapping, 0, 0, "<B")
        for sub, entry in enumerate(entries, 1):
            self.write(node, mapping, sub, entry, "<I")
        self.write(node, mapping, 0, len(entries), "<B")
        self.write(node, comm, 2, transmission, "<B")
        self.write(node, comm, 1, cob_id, "<I")

    def enable(self, node: int):
        self.write(node, 0x6060, 0, 10, "<b")
        for controlword in (0x06, 0x07, 0x0F):
            self.write(node, 0x6040, 0, controlword, "<H")


class ToyPlant:
    """Six decoupled unit inertias, gauges proportional to the torques: all the CiA 301 / 402
    tests need (the real plant, whose numba kernels may have to be compiled first, is used
    where the physics matter: the lockstep test)."""

    def __init__(self):
        self.reset()

    def reset(self):
        self.time = 0.0
        self.theta = np.linspace(0.1, 0.6, 6)
        self.omega = np.zeros(6)
        self.strain = np.zeros(8)

    def step(self, dt, tau):
        self.omega = self.omega + np.asarray(tau) * dt
        self.theta = self.theta + self.omega * dt
        self.strain = np.r_[tau, tau[:2]] * 1e-5
        self.time += dt

    def outputs(self):
        return types.SimpleNamespace(time=self.time, theta=self.theta.copy(), omega=self.omega.copy(),
                                     strain=self.strain.copy())


@pytest.fixture(scope="module")
def shared_plant():
    plant = Plant(default_parameters(modes_per_beam=2))
    plant.step(0.002, np.zeros(6))  # compiled (or loaded from numba's cache) before any timing matters
    return plant


def _open(layout_path, plant, sensor_model=None):
    layout = load_layout(layout_path)
    names = {name: f"strict-{name}-{next(_channels)}" for name in layout.buses}
    plant.reset()
    drive_buses = {name: can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
                   for name, channel in names.items()}
    clients = {name: Client(channel) for name, channel in names.items()}
    devices = StrictDriveSet(layout, drive_buses, plant=plant, sensor_model=sensor_model)
    return devices, clients, drive_buses


@pytest.fixture
def one_bus():
    devices, clients, buses = _open(ONE_BUS, ToyPlant())
    client = clients["arm1"]
    start = client.mark()
    devices.start()
    yield devices, client, start
    devices.stop()
    assert devices.internal_errors == [] and devices.plant_error is None
    client.close()
    for bus in buses.values():
        bus.shutdown()


@pytest.fixture
def two_buses(shared_plant):
    devices, clients, buses = _open(TWO_BUSES, shared_plant)
    devices.start()
    yield devices, clients
    devices.stop()
    assert devices.internal_errors == [] and devices.plant_error is None
    for client in clients.values():
        client.close()
    for bus in buses.values():
        bus.shutdown()


def _wait_until(condition, timeout=1.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.002)
    return condition()


# -- files -------------------------------------------------------------------------------------------
def test_eds_files_are_the_generators_output():
    for name, text in eds_gen.files().items():
        assert (eds_gen.HERE / name).read_bytes() == text.encode("latin-1"), name


def test_eds_pdo_records():
    from tests.strict_drives import od

    for name, count in (("drive_2pdo.eds", 2), ("drive_8pdo.eds", 8)):
        d = od.load_eds(eds_gen.HERE / name, 5)
        assert [i for i in range(0x1400, 0x1600) if i in d] == list(range(0x1400, 0x1400 + count))
        assert [i for i in range(0x1800, 0x1A00) if i in d] == list(range(0x1800, 0x1800 + count))
        for n in range(count):
            assert sorted(d.objects[0x1400 + n].subs) == [0, 1, 2] and d.get(0x1400 + n, 0) == 2
            assert sorted(d.objects[0x1800 + n].subs) == [0, 1, 2, 3] and d.get(0x1800 + n, 0) == 3
        assert d.get(0x1000) == 0x00020192 and d.get(0x6076) == RATED and d.get(0x1400, 1) == 0x205
    amplifier = od.load_eds(eds_gen.HERE / "amplifier.eds", 7)
    assert not any(i in amplifier for i in range(0x1400, 0x1800))
    assert amplifier.get(0x1000) == 0x00040191 and amplifier.get(0x1801, 1) == 0x287


def test_layout_reports_every_problem(tmp_path):
    layout = load_layout(TWO_BUSES)
    assert [n.id for n in layout.nodes] == list(range(1, 8))
    assert [n.bus for n in layout.nodes] == ["arm1"] * 3 + ["arm2"] * 4
    assert layout.nodes[0].rated_torque_mNm == RATED and layout.nodes[0].velocity_unit_rad_s == VEL_UNIT
    assert layout.nodes[0].encoder_counts_per_rev == CPR and layout.nodes[6].strain_per_count == STRAIN_UNIT
    bad = tmp_path / "bad.toml"
    bad.write_text('[buses.a]\nchannel = "x"\n[[nodes]]\n'
                   'id = 1\nrole = "joint 9"\nbus = "b"\neds = "no.eds"\n')
    with pytest.raises(LayoutError) as error:
        load_layout(bad)
    text = str(error.value)
    assert "role" in text and "bus 'b'" in text and "no.eds" in text and "encoder_counts_per_rev" in text


# -- CiA 301 -----------------------------------------------------------------------------------------
def test_boot_up_device_type_and_segmented_upload(one_bus):
    devices, client, start = one_bus
    for node in range(1, 8):
        boot = client.wait(0x700 + node, start)
        assert boot is not None and bytes(boot.data) == b"\x00", node
        assert devices.nmt_state(node) == "pre-operational"
    assert client.read(1, 0x1000) == 0x00020192
    assert client.read(4, 0x1000) == 0x00020192
    assert client.read(7, 0x1000) == 0x00040191
    assert client.read(3, 0x6076) == RATED
    assert client.read(2, 0x6502) == 0x200
    assert client.read(5, 0x6041, fmt="<H") & 0x4F == 0x40  # switch on disabled
    assert client.upload(1, 0x1008).decode() == "strict CiA 402 servo drive, 8 RPDOs / 8 TPDOs"
    assert client.upload(7, 0x1008).decode().startswith("strict CiA 401")
    assert client.read(1, 0x1018, 1) == eds_gen.VENDOR_ID
    # a segmented download of a 4-byte object is legal; of the wrong size it is aborted
    client.download(1, 0x1017, 0, struct.pack("<H", 0), segmented=True)
    assert client.abort_of(client.download, 1, 0x1017, 0, b"\x00\x00\x00", True) == 0x06070010


def test_sdo_abort_codes(one_bus):
    devices, client, _ = one_bus
    assert client.abort_of(client.upload, 1, 0x2000, 0) == 0x06020000
    assert client.abort_of(client.upload, 1, 0x1018, 5) == 0x06090011
    assert client.abort_of(client.upload, 1, 0x6041, 1) == 0x06090011
    for node in (1, 4):  # the 8-PDO and the 2-PDO drive: no event timer in any RPDO record
        assert client.abort_of(client.upload, node, 0x1400, 5) == 0x06090011
        assert client.abort_of(client.write, node, 0x1400, 5, 6, "<H") == 0x06090011
        assert client.abort_of(client.upload, node, 0x1401, 3) == 0x06090011
        assert client.abort_of(client.upload, node, 0x1800, 5) == 0x06090011
    assert client.read(1, 0x1407, 0, "<B") == 2 and client.read(1, 0x1A07, 0, "<B") == 0
    assert client.abort_of(client.upload, 4, 0x1402, 0) == 0x06020000
    assert client.abort_of(client.upload, 4, 0x1802, 0) == 0x06020000
    for index in (0x1400, 0x1600, 0x1401):  # the amplifier has no RPDO at all
        assert client.abort_of(client.upload, 7, index, 0) == 0x06020000
    assert client.read(7, 0x1803, 0, "<B") == 3
    assert client.abort_of(client.write, 1, 0x6041, 0, 0, "<H") == 0x06010002  # read-only
    assert client.abort_of(client.write, 1, 0x1000, 0, 0, "<I") == 0x06010002
    assert client.abort_of(client.write, 1, 0x1400, 0, 2, "<B") == 0x06010002  # const
    assert client.abort_of(client.write, 1, 0x6040, 0, 6, "<I") == 0x06070010  # length
    assert client.abort_of(client.write, 1, 0x6060, 0, 3, "<b") == 0x06090030  # mode not supported
    assert client.abort_of(client.write, 1, 0x605A, 0, 9, "<h") == 0x06090031  # above HighLimit
    assert client.abort_of(client.write, 1, 0x1003, 0, 1, "<B") == 0x06090030
    assert client.abort_of(client.write, 1, 0x1005, 0, 0x40000080, "<I") == 0x06090030  # no SYNC producer
    assert client.abort_of(client.write, 1, 0x1400, 2, 245, "<B") == 0x06090030  # reserved type
    assert client.abort_of(client.write, 1, 0x1800, 2, 253, "<B") == 0x06090030  # RTR only: not supported
    assert client.abort_of(client.write, 1, 0x1800, 3, 10, "<H") == 0x08000022  # inhibit of a valid TPDO
    block = client.abort_of(client._request, 1, struct.pack("<BHB", 0xA0, 0x1000, 0))
    assert block == 0x05040001
    # 0x1016: one node monitored by one entry only
    client.write(1, 0x1016, 1, MASTER << 16 | 100, "<I")
    assert client.abort_of(client.write, 1, 0x1016, 2, MASTER << 16 | 200, "<I") == 0x06040043
    client.write(1, 0x1016, 1, 0, "<I")


def test_pdo_mapping_rules(one_bus):
    devices, client, _ = one_bus
    node = 2
    # RPDO 1 is valid (factory: controlword, event-driven): its mapping cannot be changed
    assert client.read(node, 0x1400, 1) == 0x202
    assert client.abort_of(client.write, node, 0x1600, 0, 0, "<B") == 0x08000022
    assert client.abort_of(client.write, node, 0x1600, 1, 0x60710010, "<I") == 0x08000022
    # nor its CAN-ID while it is valid
    assert client.abort_of(client.write, node, 0x1400, 1, 0x222, "<I") == 0x06090030
    client.write(node, 0x1400, 1, 0x202, "<I")  # the same value: no change, accepted
    client.write(node, 0x1400, 1, 0x80000202, "<I")  # invalid now
    # sub 0 still 1: the entries stay locked
    assert client.abort_of(client.write, node, 0x1600, 1, 0x60710010, "<I") == 0x08000022
    client.write(node, 0x1600, 0, 0, "<B")
    # read-only: not in an RPDO
    assert client.abort_of(client.write, node, 0x1600, 1, 0x60410010, "<I") == 0x06040041
    assert client.abort_of(client.write, node, 0x1600, 1, 0x60400020, "<I") == 0x06040041  # wrong length
    assert client.abort_of(client.write, node, 0x1600, 1, 0x20000010, "<I") == 0x06040041  # no such object
    assert client.abort_of(client.write, node, 0x1600, 1, 0x60760020, "<I") == 0x06040041  # not mappable
    assert client.abort_of(client.write, node, 0x1600, 0, 4, "<B") == 0x06040041  # entries 2..4 empty
    client.write(node, 0x1600, 1, 0x60400010, "<I")
    client.write(node, 0x1600, 2, 0x00050008, "<I")  # a dummy byte (UNSIGNED8)
    client.write(node, 0x1600, 3, 0x60710010, "<I")
    client.write(node, 0x1600, 0, 3, "<B")
    for restricted in (0x705, 0x585, 0x0F0 - 0x80):
        assert client.abort_of(client.write, node, 0x1400, 1, restricted, "<I") == 0x06090030  # CiA 301
    assert client.abort_of(client.write, node, 0x1400, 1, 0x302, "<I") == 0x06090030  # RPDO 2 has it
    client.write(node, 0x1400, 1, 0x222, "<I")  # valid with a new CAN-ID
    assert devices.nodes[node].rpdos[0].entries == [(0x6040, 0, 16), (0x0005, 0, 8), (0x6071, 0, 16)]
    # a TPDO: dummies cannot be mapped, more than 64 bits is too long
    client.write(node, 0x1800, 1, 0x80000182, "<I")
    client.write(node, 0x1A00, 0, 0, "<B")
    assert client.abort_of(client.write, node, 0x1A00, 1, 0x00050008, "<I") == 0x06040041
    for sub, entry in enumerate((0x60640020, 0x606C0020, 0x60410010), 1):
        client.write(node, 0x1A00, sub, entry, "<I")
    assert client.abort_of(client.write, node, 0x1A00, 0, 3, "<B") == 0x06040042
    assert client.abort_of(client.write, node, 0x1A00, 0, 9, "<B") == 0x06040042
    client.write(node, 0x1A00, 0, 2, "<B")  # 64 bits: fits
    assert client.abort_of(client.write, node, 0x1801, 1, 0x80000182, "<I") is None  # invalid: any id
    assert client.abort_of(client.write, node, 0x1801, 1, 0x282, "<I") is None
    assert client.abort_of(client.write, node, 0x1800, 1, 0x282, "<I") == 0x06090030  # TPDO 2 has it
    client.write(node, 0x1800, 1, 0x182, "<I")
    # the amplifier: its TPDO 2 is valid from the factory (analog inputs 1-4)
    assert client.read(7, 0x1A01, 1) == 0x64010110
    assert client.abort_of(client.write, 7, 0x1A01, 0, 0, "<B") == 0x08000022
    assert client.abort_of(client.write, 7, 0x1A00, 1, 0x64010910, "<I") == 0x06040041  # sub 9: no input


def test_pdos_only_in_operational_and_nmt(one_bus):
    devices, client, _ = one_bus
    client.map_pdo(1, 0x1800, 0x181, [0x60410010], 1)
    start = client.mark()
    client.sync()
    client.send(0x201, struct.pack("<H", 0x06))  # RPDO 1 (factory: controlword, event-driven)
    assert client.wait(0x181, start, timeout=0.1) is None  # pre-operational: no PDO
    assert devices.cia402_state(1) == "switch on disabled"
    client.nmt(0x01, 1)
    assert _wait_until(lambda: devices.nmt_state(1) == "operational")
    start = client.mark()
    client.sync()
    assert client.wait(0x181, start) is not None
    client.write(1, 0x1017, 0, 20, "<H")
    client.write(2, 0x1017, 0, 20, "<H")
    client.nmt(0x02, 1)  # stopped: neither PDOs nor SDO, heartbeat goes on
    assert _wait_until(lambda: devices.nmt_state(1) == "stopped")
    start = client.mark()
    client.send(0x601, struct.pack("<BHB4x", 0x40, 0x1000, 0))
    client.sync()
    assert client.wait(0x581, start, timeout=0.1) is None
    assert client.wait(0x181, start, timeout=0.01) is None
    beat = client.wait(0x701, start, timeout=0.2)
    assert beat is not None and bytes(beat.data) == b"\x04"
    assert bytes(client.wait(0x702, start, timeout=0.2).data) == b"\x7f"
    # reset communication: boot-up, the communication objects back to their defaults
    start = client.mark()
    client.nmt(0x82, 2)
    assert bytes(client.wait(0x702, start, predicate=lambda m: bytes(m.data) == b"\x00").data) == b"\x00"
    assert client.read(2, 0x1017, fmt="<H") == 0
    client.write(2, 0x6060, 0, 10, "<b")
    client.nmt(0x82, 2)
    assert client.read(2, 0x6060, fmt="<b") == 10  # the application keeps its values
    client.nmt(0x81, 2)
    assert _wait_until(lambda: devices.nodes[2].booted == 4)
    assert client.read(2, 0x6060, fmt="<b") == 0 and client.read(2, 0x6061, fmt="<b") == 0
    client.nmt(0x81, 1)  # reset node from stopped
    assert _wait_until(lambda: devices.nmt_state(1) == "pre-operational")
    assert client.read(1, 0x1800, 2, "<B") == 255 and client.read(1, 0x1017, fmt="<H") == 0


# -- CiA 402 -----------------------------------------------------------------------------------------
def test_enable_sequence_and_state_machine(one_bus):
    devices, client, _ = one_bus
    node = 3

    def status():
        return client.read(node, 0x6041, fmt="<H")

    assert status() & 0x4F == 0x40
    client.write(node, 0x6071, 0, 250, "<h")
    client.write(node, 0x6060, 0, 10, "<b")
    assert client.read(node, 0x6061, fmt="<b") == 10
    client.write(node, 0x6040, 0, 0x06, "<H")
    assert status() & 0x6F == 0x21 and devices.cia402_state(node) == "ready to switch on"
    client.write(node, 0x6040, 0, 0x07, "<H")
    assert status() & 0x6F == 0x23
    assert client.read(node, 0x6077, fmt="<h") == 0  # switched on: no torque
    client.write(node, 0x6040, 0, 0x0F, "<H")
    assert status() & 0x6F == 0x27 and devices.cia402_state(node) == "operation enabled"
    assert client.read(node, 0x6077, fmt="<h") == 250
    assert devices.nodes[node].applied_nm == pytest.approx(250 * RATED / 1e6)
    assert client.abort_of(client.write, node, 0x6076, 0, 1000, "<I") == 0x08000022
    client.write(node, 0x6060, 0, 0, "<b")  # no mode: no torque
    assert client.read(node, 0x6077, fmt="<h") == 0
    client.write(node, 0x6060, 0, 10, "<b")
    client.write(node, 0x6040, 0, 0x07, "<H")  # disable operation
    assert status() & 0x6F == 0x23
    client.write(node, 0x6040, 0, 0x8F, "<H")  # bit 7 set: no command taken
    assert status() & 0x6F == 0x23
    client.write(node, 0x6040, 0, 0x0F, "<H")
    client.write(node, 0x6040, 0, 0x02, "<H")  # quick stop, option 2: on to switch on disabled
    assert status() & 0x4F == 0x40
    assert ("operation enabled", "quick stop active") in devices.nodes[node].transitions
    client.write(node, 0x605A, 0, 6, "<h")  # option 6: stays in quick stop active
    for controlword in (0x06, 0x0F, 0x02):  # shutdown, switch on + enable operation (3 + 4), quick stop
        client.write(node, 0x6040, 0, controlword, "<H")
    assert status() & 0x6F == 0x07 and client.read(node, 0x6077, fmt="<h") == 0
    client.write(node, 0x6040, 0, 0x0F, "<H")  # 16: back to operation enabled
    assert status() & 0x6F == 0x27
    client.write(node, 0x6040, 0, 0x00, "<H")  # disable voltage
    assert status() & 0x4F == 0x40


def test_heartbeat_consumer_in_pre_operational_faults_and_fault_reset(one_bus):
    devices, client, _ = one_bus
    node = 4
    client.write(node, 0x1016, 1, MASTER << 16 | 80, "<I")  # watch node 0x7D, 80 ms
    start = client.mark()
    for _ in range(8):  # heartbeats every 20 ms: no fault
        client.send(0x700 + MASTER, b"\x05")
        time.sleep(0.02)
    assert devices.cia402_state(node) == "switch on disabled"
    emcy = client.wait(0x80 + node, start, timeout=0.5)  # the heartbeat stops
    assert emcy is not None
    code, register = struct.unpack_from("<HB", bytes(emcy.data))
    assert code == 0x8130 and register & 0x11 == 0x11 and len(emcy.data) == 8
    assert client.read(node, 0x6041, fmt="<H") & 0x4F == 0x08
    assert client.read(node, 0x603F, fmt="<H") == 0x8130 == devices.error_code(node)
    assert client.read(node, 0x1001, fmt="<B") & 0x11 == 0x11
    assert client.read(node, 0x1003, 0, "<B") == 1 and client.read(node, 0x1003, 1) & 0xFFFF == 0x8130
    assert devices.nmt_state(node) == "pre-operational"
    assert devices.cia402_state(5) == "switch on disabled"  # not configured: not affected
    # the consumer is still armed and timed out: a fault reset does not work
    client.write(node, 0x6040, 0, 0x00, "<H")
    client.write(node, 0x6040, 0, 0x80, "<H")
    assert devices.cia402_state(node) == "fault"
    client.write(node, 0x1016, 1, 0, "<I")  # disarmed
    client.write(node, 0x6040, 0, 0x80, "<H")  # no 0 -> 1 edge: still fault
    assert devices.cia402_state(node) == "fault"
    start = client.mark()
    client.write(node, 0x6040, 0, 0x00, "<H")
    client.write(node, 0x6040, 0, 0x80, "<H")
    assert client.read(node, 0x6041, fmt="<H") & 0x4F == 0x40
    assert client.read(node, 0x603F, fmt="<H") == 0 and client.read(node, 0x1001, fmt="<B") == 0
    reset = client.wait(0x80 + node, start)
    assert reset is not None and bytes(reset.data) == bytes(8)


def test_heartbeat_timeout_in_operational(one_bus):
    """In operational the drive faults and 0x1029 = 0 takes it to pre-operational; the
    amplifier reports EMCY 0x8130 and clears it when the heartbeat comes back."""
    devices, client, _ = one_bus
    for node in (6, 7):
        client.write(node, 0x1016, 2, MASTER << 16 | 150, "<I")
    client.enable(6)
    client.nmt(0x01)
    assert _wait_until(lambda: devices.nmt_state(7) == "operational")
    start = client.mark()
    client.send(0x700 + MASTER, b"\x05")
    for node in (6, 7):
        emcy = client.wait(0x80 + node, start, timeout=0.5)
        assert emcy is not None and struct.unpack_from("<H", bytes(emcy.data))[0] == 0x8130
    assert devices.cia402_state(6) == "fault" and devices.nodes[6].applied_nm == 0.0
    assert _wait_until(lambda: devices.nmt_state(6) == "pre-operational" == devices.nmt_state(7))
    assert devices.error_register(7) == 0x11
    start = client.mark()
    client.send(0x700 + MASTER, b"\x05")  # it comes back: the amplifier's error is gone
    clear = client.wait(0x87, start)
    assert clear is not None and bytes(clear.data) == bytes(8) and devices.error_register(7) == 0
    assert devices.cia402_state(6) == "fault"  # a CiA 402 fault stays until its reset
    client.write(6, 0x1016, 2, 0, "<I")
    client.write(6, 0x6040, 0, 0x80, "<H")
    assert devices.cia402_state(6) == "switch on disabled" and devices.error_code(6) == 0


def test_sync_rpdo_acts_at_the_next_sync(one_bus):
    devices, client, _ = one_bus
    node = 1
    client.map_pdo(node, 0x1400, 0x201, [0x60400010, 0x60710010], 1)
    client.map_pdo(node, 0x1800, 0x181, [0x60640020, 0x606C0020], 1)
    client.map_pdo(node, 0x1801, 0x281, [0x60410010, 0x60770010], 1)
    client.enable(node)
    client.nmt(0x01, node)
    assert _wait_until(lambda: devices.nmt_state(node) == "operational")

    def cycle():
        start = client.mark()
        client.sync()
        first, second = client.wait(0x181, start), client.wait(0x281, start)
        assert first is not None and second is not None
        return struct.unpack("<ii", first.data), struct.unpack("<Hh", second.data)

    (position, velocity), (status, torque) = cycle()  # SYNC 0
    assert status & 0x6F == 0x27 and torque == 0
    assert position == round(devices.plant.outputs().theta[0] / (2 * math.pi) * CPR)
    client.send(0x201, struct.pack("<Hh", 0x0F, 400))
    # not on arrival (the SDO reads below are answered after the RPDO, by the same reader): neither the target nor the torque has changed before the next SYNC
    assert client.read(node, 0x6071, fmt="<h") == 0 and client.read(node, 0x6077, fmt="<h") == 0
    _, (status, torque) = cycle()  # SYNC 1: the sample before the latched data act
    assert torque == 0
    assert _wait_until(lambda: devices.value(node, 0x6077) == 400)
    assert client.read(node, 0x6071, fmt="<h") == 400
    _, (status, torque) = cycle()  # SYNC 2: it acted over [T, 2T]
    assert torque == 400
    history = devices.torque_history
    assert history.shape == (2, 6)
    assert history[0, 0] == 0.0 and history[1, 0] == pytest.approx(400 * RATED / 1e6) == 0.8
    # an event-driven RPDO (transmission type 255) acts on arrival
    client.write(node, 0x1400, 2, 255, "<B")
    client.send(0x201, struct.pack("<Hh", 0x0F, -150))
    assert _wait_until(lambda: devices.value(node, 0x6077) == -150)
    assert client.read(node, 0x6071, fmt="<h") == -150
    _, (_, torque) = cycle()  # SYNC 3: acted over [2T, 3T] already
    assert torque == -150 and devices.torque_history[2, 0] == pytest.approx(-0.3)
    # a controlword in a synchronous RPDO also waits for the SYNC
    client.write(node, 0x1400, 2, 1, "<B")
    client.send(0x201, struct.pack("<Hh", 0x07, 0))
    client.read(node, 0x6041, fmt="<H")  # answered after the RPDO was handled
    assert devices.cia402_state(node) == "operation enabled"
    _, (status, torque) = cycle()
    assert status & 0x6F == 0x27 and devices.cia402_state(node) == "switched on"
    # a short RPDO is not processed (EMCY 0x8210)
    start = client.mark()
    client.send(0x201, b"\x0F")
    emcy = client.wait(0x81, start)
    assert emcy is not None and struct.unpack_from("<H", bytes(emcy.data))[0] == 0x8210


def test_lockstep_over_two_buses_against_a_reference_plant(two_buses):
    devices, clients = two_buses
    arm1, arm2 = clients["arm1"], clients["arm2"]
    name_of = {node: "arm1" if node <= 3 else "arm2" for node in range(1, 8)}
    bus_of = {node: clients[name] for node, name in name_of.items()}
    for node in range(1, 7):
        c = bus_of[node]
        c.map_pdo(node, 0x1400, 0x200 + node, [0x60400010, 0x60710010], 1)
        c.map_pdo(node, 0x1800, 0x180 + node, [0x60640020, 0x606C0020], 1)
        c.map_pdo(node, 0x1801, 0x280 + node, [0x60410010, 0x60770010], 1)
        c.enable(node)
    arm2.map_pdo(7, 0x1801, 0x287, [0x64010110 + 0x100 * g for g in range(4)], 1)  # TPDO 2 remapped in place
    arm2.map_pdo(7, 0x1802, 0x387, [0x64010510 + 0x100 * g for g in range(4)], 1)
    arm1.map_pdo(1, 0x1807, 0x4A1, [0x60770010, 0x60410010], 2)  # the 8th TPDO, every 2nd SYNC
    for c in (arm1, arm2):
        c.nmt(0x01)
    assert _wait_until(lambda: all(devices.nmt_state(n) == "operational" for n in range(1, 8)))
    commands = {1: 500, 2: -200, 3: 100, 4: -300, 5: 250, 6: 50}  # per mille of 2 N m
    cycles, first_command = 12, 2
    reference = Plant(default_parameters(modes_per_beam=2))
    sensors = Sensors(SensorModel.exact())
    tpdo8 = []
    for k in range(cycles):
        start = {name: c.mark() for name, c in clients.items()}
        arm1.sync()
        if k == 3:  # only one bus has seen SYNC 3: the plant waits, no TPDO of SYNC 3 anywhere
            time.sleep(0.05)
            assert devices.samples == 3 and arm1.wait(0x181, start["arm1"], timeout=0.0) is None
        arm2.sync()
        frames = {node: bus_of[node].wait(0x180 + node, start[name_of[node]]) for node in range(1, 7)}
        status = {node: bus_of[node].wait(0x280 + node, start[name_of[node]]) for node in range(1, 7)}
        gauges = [arm2.wait(0x287, start["arm2"]), arm2.wait(0x387, start["arm2"])]
        assert all(frames.values()) and all(status.values()) and all(gauges)
        if k % 2 == 1:
            tpdo8.append(arm1.wait(0x4A1, start["arm1"]))
        # the reference: torques from SYNC first_command + 1 on (sent after SYNC first_command)
        if k > 0:
            acting = k - 1 >= first_command + 1
            tau = np.array([commands[j] * RATED / 1e6 if acting else 0.0 for j in range(1, 7)])
            reference.step(0.002, tau)
        out = reference.outputs()
        theta, omega, strain = sensors.measure(k, out.theta, out.omega, out.strain)
        for node in range(1, 7):
            position, velocity = struct.unpack("<ii", frames[node].data)
            assert position == round(theta[node - 1] / (2 * math.pi) * CPR), (k, node)
            assert velocity == round(omega[node - 1] / VEL_UNIT), (k, node)
            _, torque = struct.unpack("<Hh", status[node].data)
            assert torque == (commands[node] if k >= first_command + 2 else 0), (k, node)
        inputs = struct.unpack("<4h", gauges[0].data) + struct.unpack("<4h", gauges[1].data)
        assert list(inputs) == [max(-32768, min(32767, round(s / STRAIN_UNIT))) for s in strain], k
        if k == first_command:
            for node in range(1, 7):
                bus_of[node].send(0x200 + node, struct.pack("<Hh", 0x0F, commands[node]))
    assert len(tpdo8) == cycles // 2 and all(tpdo8)
    history = devices.torque_history
    assert history.shape == (cycles - 1, 6)
    assert np.all(history[:first_command + 1] == 0.0)
    assert np.allclose(history[first_command + 1:], [commands[j] * RATED / 1e6 for j in range(1, 7)])
    assert np.any(np.abs(reference.outputs().omega) > 1e-3)  # the plant did move


def test_event_driven_tpdos_inhibit_time_and_cia401_interrupt_enable(one_bus):
    devices, client, _ = one_bus
    client.write(5, 0x1800, 1, 0x80000185, "<I")
    client.write(5, 0x1800, 3, 1000, "<H")  # 100 ms, while the TPDO is invalid
    client.write(5, 0x1800, 1, 0x185, "<I")
    start = client.mark()
    client.nmt(0x01)
    first = client.wait(0x185, start)  # an event-driven TPDO goes out once on entering operational
    assert first is not None and struct.unpack("<H", first.data)[0] & 0x4F == 0x40
    client.write(5, 0x6040, 0, 0x06, "<H")  # a change of the statusword: sent, after the inhibit time
    second = client.wait(0x185, start, predicate=lambda m: m is not first)
    assert second is not None and struct.unpack("<H", second.data)[0] & 0x6F == 0x21
    assert second.timestamp - first.timestamp >= 0.095
    # the amplifier's factory TPDOs 2 and 3 are event-driven: nothing until 0x6423 is TRUE
    client.sync()
    client.read(7, 0x1000, fmt="<I")  # answered after the SYNC (and anything it sends) was handled
    assert client.seen(0x287, start) == [] and client.seen(0x387, start) == []
    client.write(7, 0x6423, 0, 1, "<B")
    assert client.wait(0x287, start) is not None and client.wait(0x387, start) is not None
    assert client.abort_of(client.write, 7, 0x6423, 0, 2, "<B") == 0x06090030  # BOOLEAN
