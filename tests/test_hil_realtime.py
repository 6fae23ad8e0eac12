"""Real-time behaviour on the host, on python-can's virtual bus: the emulator's real-time clock
answers a SYNC from frames sampled one period ahead and follows the wall clock, and the
adapter's operating-system settings take effect and are withdrawn."""

from __future__ import annotations

import os
import struct
import threading
import time

import numpy as np
import pytest
from coflex.hil import DriveEmulator, Protocol, open_bus
from coflex.hil.protocol import DRIVE_COMMANDS, DRIVE_STATES, FAULT_CODES
from coflex.hil.realtime import CPU_DMA_LATENCY, LatencySettings, LatencyTuning
from coflex.plant import Plant, default_parameters

PERIOD = 0.002


def system_dma_latency() -> int:
    """The kernel's current PM QoS target for CPU wake-up latency, in us."""
    fd = os.open(CPU_DMA_LATENCY, os.O_RDONLY)
    try:
        return struct.unpack("i", os.read(fd, 4))[0]
    finally:
        os.close(fd)


class Clock:
    """The emulator's wall clock, set by the test: the timing is then exactly the test's (from
    0, so that plant time and clock time agree to the last bit)."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Drives:
    """A real-time emulator driven frame by frame from the test, as the adapter would."""

    def __init__(self, channel: str, clock=time.perf_counter):
        self.protocol = p = Protocol.load("classic")
        self.clock = clock
        self.buses = [open_bus("virtual", channel) for _ in range(2)]
        self.emulator = DriveEmulator(self.buses[0], p, clock="realtime", period=PERIOD, watchdog_timeout=10.0,
                                      timer=clock)
        self.emulator.handle(p.frame(p.drive_command, {"command": DRIVE_COMMANDS["enable"], "target": 0}))

    def at(self, periods: float) -> None:
        """Set the test's clock to ``periods`` control periods."""
        self.clock.now = periods * PERIOD

    def sync(self, k: int) -> tuple[list, bool]:
        """SYNC ``k`` handled: the sensor frames it was answered with, and whether the plant
        had to be integrated to answer it."""
        p = self.protocol
        while self.buses[1].recv(0) is not None:
            pass
        plant = self.emulator.plant
        before = plant.time, plant.counters["rhs_evaluations"]
        self.emulator.handle(p.frame(p.sync, counter=k))
        integrated = (plant.time, plant.counters["rhs_evaluations"]) != before
        frames = []
        while (frame := self.buses[1].recv(0)) is not None:
            frames.append(frame)
        return frames, integrated

    def torques(self, k: int, tau: float) -> None:
        p = self.protocol
        for message in p.torque_messages:
            self.emulator.handle(p.frame(message, {s.name: tau for s in message.signals
                                                   if s.name.startswith("tau_")}, counter=k))

    def cycle(self, k: int, torques_at: float, sync_at: float, tau: float = 0.5) -> tuple[list, bool]:
        """Cycle ``k - 1``'s torques at ``torques_at``, then SYNC ``k`` at ``sync_at`` (periods)."""
        self.at(torques_at)
        self.torques(k - 1, tau)
        self.at(sync_at)
        return self.sync(k)

    def close(self):
        for bus in self.buses:
            bus.shutdown()


@pytest.fixture
def drives(request):
    """Drives on the test's clock, on a virtual channel of the test's own."""
    bed = Drives(request.node.name, Clock())
    yield bed
    bed.close()


def test_realtime_emulator_answers_a_timely_sync_from_frames_sampled_a_period_ahead(drives):
    rng = np.random.default_rng(3)
    frames, _ = drives.sync(0)
    assert len(frames) == len(drives.protocol.sensor_messages)
    sync_times = [0.0]
    for k in range(1, 40):
        # the torques 0.2 periods after SYNC, the next SYNC with a jitter of 5 %
        frames, integrated = drives.cycle(k, k - 1 + 0.2, k + rng.uniform(-0.05, 0.05))
        sync_times.append(drives.clock.now)
        assert len(frames) == len(drives.protocol.sensor_messages)
        assert not integrated, f"SYNC {k} on time, but the plant was integrated to answer it"
    # sampled on the schedule: within the tolerance of each SYNC, a period apart but for a
    # tenth of the jitter that the schedule follows
    times = drives.emulator.trace()["time"]
    assert np.all(np.abs(times - sync_times) <= 0.1 * PERIOD)
    assert np.all(np.abs(np.diff(times) - PERIOD) <= 0.1 * 0.1 * PERIOD + 1e-12)
    assert drives.emulator.plant.time == pytest.approx(drives.clock.now, abs=1.1 * PERIOD)


def test_the_schedule_follows_a_controller_whose_clock_runs_fast(drives):
    # 0.5 % fast, far beyond any crystal: untracked, the offsets would pass the tolerance in 20 cycles
    drives.sync(0)
    late = sum(drives.cycle(k, (k - 1 + 0.2) * 0.995, k * 0.995)[1] for k in range(1, 200))
    assert late == 0, f"{late} SYNCs off the schedule"
    assert drives.emulator.off_schedule_syncs == 0


def test_a_late_sync_does_not_move_the_schedule(drives):
    drives.sync(0)
    # SYNC 3 late, 4 catching up; the torques 0.2 periods after each SYNC's schedule or 0.05 after its arrival
    cycles = ((0.2, 1.0), (1.2, 2.0), (2.2, 3.3), (3.35, 3.55), (3.6, 5.0), (5.05, 6.0))
    integrated = [drives.cycle(k, torques_at, sync_at)[1] for k, (torques_at, sync_at) in enumerate(cycles, start=1)]
    assert integrated == [False, False, True, True, False, False]


def test_realtime_emulator_samples_a_late_sync_at_its_own_time(drives):
    drives.sync(0)
    drives.at(0.2)
    drives.torques(0, 0.5)
    ahead = drives.emulator.plant.outputs()  # sampled for a SYNC one period after the first
    drives.at(4)  # three periods late
    frames, integrated = drives.sync(1)
    assert integrated and len(frames) == len(drives.protocol.sensor_messages)
    assert drives.emulator.trace()["time"][1] == pytest.approx(4 * PERIOD, abs=1e-12)
    # the frames carry that sample, not the one taken ahead
    out = drives.emulator.plant.outputs()
    theta = {n: v for f in frames for n, v in drives.protocol.decode(f)[1].items() if n.startswith("theta_")}
    counts = 2 * np.pi / 2**20
    for n in range(6):
        assert theta[f"theta_{n + 1}"] == pytest.approx(out.theta[n], abs=counts)
    assert max(abs(a - b) for a, b in zip(out.theta, ahead.theta)) > 10 * counts


@pytest.mark.parametrize("offset, answered_ahead", [(0.09, True), (-0.09, True), (0.11, False), (-0.11, False)])
def test_sync_tolerance_is_ten_percent_of_a_period_either_way(drives, offset, answered_ahead):
    drives.sync(0)
    _, integrated = drives.cycle(1, 0.2, 1 + offset)
    assert integrated is not answered_ahead
    expected = PERIOD if answered_ahead else (1 + offset) * PERIOD
    assert drives.emulator.trace()["time"][1] == pytest.approx(expected, abs=1e-12)


def test_early_syncs_do_not_run_the_plant_ahead_of_the_clock(drives):
    # a controller at twice the emulator's rate: every SYNC half a period early
    drives.sync(0)
    for k in range(1, 21):
        drives.cycle(k, (k - 0.8) / 2, k / 2)
        assert drives.emulator.plant.time == pytest.approx(k * PERIOD / 2, abs=1e-12)


def test_an_emergency_stop_before_the_next_sync_acts_at_its_own_time(drives):
    """The plant was integrated ahead with the new torque; the stop takes it back. Truth: a
    second plant stepped over the same intervals with the torque the drives applied."""
    p = drives.protocol
    reference = Plant(default_parameters(modes_per_beam=2))
    reference.set_state(drives.emulator.plant.get_state())
    drives.sync(0)
    drives.at(0.2)
    drives.torques(0, 2.0)
    drives.at(0.3)
    drives.emulator.handle(p.frame(p.emergency_stop, {"reason": 2}))
    drives.at(1)
    drives.sync(1)
    for t, tau in ((0.2 * PERIOD, 0.0), (0.3 * PERIOD, 2.0), (PERIOD, 0.0)):
        reference.step(t - reference.time, np.full(6, tau))
    assert drives.emulator.plant.time == reference.time
    np.testing.assert_array_equal(drives.emulator.plant.get_state().z, reference.get_state().z)
    assert np.all(drives.emulator.snapshot()["tau"] == 0.0)


def test_a_repeated_torque_frame_is_stale_in_real_time(drives):
    drives.sync(0)
    drives.torques(0, 0.5)
    drives.torques(0, 0.7)  # the cycle's commands were in already
    assert drives.emulator.rejected["stale"] == len(drives.protocol.torque_messages)
    assert np.all(drives.emulator.snapshot()["tau"] == 0.5)


@pytest.mark.realtime
def test_realtime_emulator_without_commands_follows_the_wall_clock():
    """The plant stays a period behind the wall clock, judged against the clock readings that
    bracket the last serve() call: a process preempted outside that call (a loaded machine)
    cannot make the plant look late."""
    drives = Drives("rt-idle")
    try:
        start = time.perf_counter()  # at most the plant's time 0: SYNC 0 is stamped after it
        drives.sync(0)
        synced = time.perf_counter()  # at least the plant's time 0
        before = after = synced
        while after < start + 0.05:  # the serving loop's idle path, without a controller
            before = time.perf_counter()
            drives.emulator.serve(idle_timeout=0.0)
            after = time.perf_counter()
        plant_time = drives.emulator.plant.time
        assert (after - start) - plant_time >= 0.99 * PERIOD  # never ahead of the clock less a period
        assert (before - synced) - plant_time <= 2 * PERIOD + 0.001  # a period behind, no more
    finally:
        drives.close()


@pytest.mark.realtime
def test_the_wall_watchdog_fires_when_only_syncs_arrive():
    """A SYNC master without torque commands: the serving loop goes straight back to the bus
    after each answer, but its housekeeping still runs at least once a period, so the drives'
    watchdog turns the torque off (SYNCs at twice the rate, so that one always comes before a
    period is over)."""
    drives = Drives("rt-sync-only")
    emulator, p = drives.emulator, drives.protocol
    emulator.watchdog_timeout = 0.02
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
    try:
        drives.sync(0)
        drives.torques(0, 0.5)
        thread.start()
        start = time.perf_counter()
        k = 1
        while time.perf_counter() < start + 0.2:
            drives.buses[1].send(p.frame(p.sync, counter=k))
            k += 1
            time.sleep(PERIOD / 2)
        stop.set()
        thread.join()
        snapshot = emulator.snapshot()
        assert set(snapshot["states"].values()) == {DRIVE_STATES["fault"]}
        assert set(snapshot["fault_codes"].values()) == {FAULT_CODES["watchdog"]}
        assert np.all(snapshot["tau"] == 0.0)
        assert any("no valid command" in text for _, text in snapshot["events"])
    finally:
        stop.set()
        drives.close()


@pytest.mark.parametrize("queued", [True, False])
def test_the_wall_watchdog_counts_a_command_waiting_on_the_bus(drives, queued):
    """The serving loop came round late (its thread was busy): a valid command already on the
    bus counts from when it arrived, as in a drive that takes frames as they come; with none
    there the watchdog turns the torque off."""
    emulator, p = drives.emulator, drives.protocol
    emulator.watchdog_timeout = 5 * PERIOD
    drives.sync(0)
    drives.cycle(1, torques_at=0.5, sync_at=1.0)  # cycle 0's torques, then SYNC 1
    drives.at(1.5)
    if queued:  # cycle 1's torques sent, not handled yet
        for message in p.torque_messages:
            drives.buses[1].send(p.frame(message, {s.name: 0.25 for s in message.signals
                                                   if s.name.startswith("tau_")}, counter=1))
    drives.at(7.0)  # the loop's next round, 5.5 periods after the last command it handled
    emulator._housekeeping()
    snapshot = emulator.snapshot()
    if queued:
        assert set(snapshot["states"].values()) == {DRIVE_STATES["enabled"]}
        assert np.all(snapshot["tau"] == 0.25)
    else:
        assert set(snapshot["fault_codes"].values()) == {FAULT_CODES["watchdog"]}
        assert np.all(snapshot["tau"] == 0.0)


def test_a_plant_far_behind_the_wall_clock_slips_instead_of_catching_up(drives):
    """The serving loop came round a second late (a host too slow for real time): the plant
    does not integrate the lost second in one go, which would leave the bus unserved for
    longer still; its clock slips, the event says so, and the schedule restarts at the next
    SYNC."""
    emulator = drives.emulator
    drives.sync(0)
    drives.cycle(1, torques_at=0.5, sync_at=1.0)
    before = emulator.plant.time
    drives.at(500.0)
    emulator._idle(drives.clock.now)  # the bus quiet
    assert emulator.plant.time - before <= 2 * PERIOD
    assert emulator.clock_slips == 1
    assert any("clock slips" in text for _, text in emulator.events)
    drives.cycle(2, torques_at=500.2, sync_at=501.0)  # on from here, a period a cycle
    _, integrated = drives.cycle(3, torques_at=501.2, sync_at=502.0)
    assert not integrated and emulator.off_schedule_syncs <= 1


class SlowPlant(Plant):
    """The plant on a host 40 times too slow for it."""

    def step(self, dt, tau):
        start = time.perf_counter()
        super().step(dt, tau)
        time.sleep(40 * (time.perf_counter() - start))


@pytest.mark.realtime
def test_an_emulator_too_slow_for_real_time_stays_responsive():
    """A controller at full rate against a plant that cannot keep up: the serving loop never
    integrates more than the lost time allows, so it stops promptly when told, and its
    clock slips are counted and logged."""
    drives = Drives("rt-slow")
    emulator, p = drives.emulator, drives.protocol
    emulator.plant = SlowPlant(default_parameters(modes_per_beam=2))
    emulator.watchdog_timeout = 0.1  # as the benchmark's: it takes the frames waiting on the bus first
    stop = threading.Event()
    thread = threading.Thread(target=emulator.serve, kwargs={"stop": stop}, daemon=True)
    try:
        thread.start()
        start = time.perf_counter()
        k = 0
        while time.perf_counter() < start + 1.0:
            drives.buses[1].send(p.frame(p.sync, counter=k))
            for message in p.torque_messages:
                drives.buses[1].send(p.frame(message, {s.name: 0.1 for s in message.signals
                                                       if s.name.startswith("tau_")}, counter=k))
            k += 1
            time.sleep(PERIOD)
        stop.set()
        thread.join(timeout=5.0)
        assert not thread.is_alive()
        assert emulator.clock_slips >= 1
        assert any("its clock slips" in text for _, text in emulator.events)
    finally:
        stop.set()
        drives.close()


@pytest.mark.skipif(not os.access(CPU_DMA_LATENCY, os.W_OK), reason=f"{CPU_DMA_LATENCY} is not writable here")
def test_pm_qos_request_holds_wake_up_latency_at_zero_and_is_withdrawn():
    before = system_dma_latency()
    with LatencyTuning(LatencySettings(pm_qos=True)) as tuning:
        assert system_dma_latency() == 0
        assert tuning.applied["pm_qos"] == "cpu_dma_latency 0 us"
    assert system_dma_latency() == before


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no POSIX scheduler interface")
def test_fifo_priority_and_affinity_are_applied_and_restored():
    policy, affinity = os.sched_getscheduler(0), os.sched_getaffinity(0)
    cpu = min(affinity)
    with LatencyTuning(LatencySettings(pm_qos=False, priority=1, cpus=(cpu,))) as tuning:
        if tuning.applied["priority"].startswith("refused"):  # an unprivileged user: recorded, not raised
            assert os.sched_getscheduler(0) == policy
        else:
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 1
        assert os.sched_getaffinity(0) == {cpu}
    assert os.sched_getscheduler(0) == policy and os.sched_getaffinity(0) == affinity


def test_bad_latency_settings_are_named():
    with pytest.raises(ValueError, match="priority = 120"):
        LatencySettings(priority=120)
    with pytest.raises(ValueError, match=r"cpus = \(4096,\)"):
        LatencySettings(cpus=(4096,))
