"""Insole receiver against the real sender over UDP on 127.0.0.1."""

from __future__ import annotations

import time

import numpy as np
import pytest

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from framework.signals import Health
from hal.codecs import insole_udp as insl
from hal.drivers.base import DeviceContext
from hal.drivers.insole_udp import InsoleUdpDriver
from hal.emulators.insole import WorldInsoleSource
from hal.emulators.world import LockedWorld
from hal.faults import FaultKind, FaultPlan, FaultPlanConfig, FaultSpec
from hal.insole_sender import (
    InsoleSender,
    InsoleSenderError,
    ReplaySource,
    SyntheticGaitSource,
    insole_sender_main,
    summarize,
)
from tests.hal.conftest import ManualClock, wait_until, walk_windows

LAYOUT = insole_layout(InsoleGeometry())


def make_driver(stale_after_s: float = 0.015) -> InsoleUdpDriver:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext(stale_after_s=stale_after_s))
    driver.start()
    return driver


def test_streaming_frames_match_the_world(world: LockedWorld) -> None:
    driver = make_driver()
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT, rate_hz=200.0)
    sender.start()
    try:
        assert wait_until(lambda: driver.stats.received >= 40)
        frame = driver.latest()
        assert frame is not None
        assert frame.cells_kpa.shape == (101,)
        fz, my, _, _ = summarize(frame.cells_kpa, LAYOUT)
        assert frame.fz_n == pytest.approx(fz, rel=1e-3)  # 0.1 kPa quantisation
        assert frame.my_nm == pytest.approx(my, rel=1e-2, abs=1e-3)
        # fresh at some instant (a loaded machine can make any one instant stale)
        assert wait_until(lambda: driver.health(time.monotonic()).health is Health.OK)
        health = driver.health(time.monotonic())
        assert health.lost == 0 and health.errors == 0
        # sane stamps, not a latency bound (bench/hal_latency.py measures those)
        assert 0.0 <= frame.meta.age_s(time.monotonic()) < 5.0
        assert 0.0 <= driver.one_way_delay_s < 1.0
    finally:
        sender.stop()
        driver.stop()
    assert wait_until(lambda: driver.health(time.monotonic()).health is Health.STALE)


def test_every_fault_class_is_detected_and_counted(world: LockedWorld) -> None:
    plan = FaultPlan(FaultPlanConfig(seed=3, faults=[
        FaultSpec(device="insole", kind=FaultKind.LOSS, probability=0.1),
        FaultSpec(device="insole", kind=FaultKind.CORRUPT, probability=0.05),
        FaultSpec(device="insole", kind=FaultKind.DUPLICATE, probability=0.05),
        FaultSpec(device="insole", kind=FaultKind.REORDER, probability=0.05),
    ]))
    driver = make_driver()
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT,
                          rate_hz=200.0, faults=plan.channel("insole"))
    sender.start()
    try:
        assert wait_until(lambda: driver.stats.received >= 150, timeout_s=5.0)
    finally:
        sender.stop()
    injected = plan.injected()["insole"]
    stats = driver.stats
    assert injected["loss"] > 0 and injected["corrupt"] > 0
    assert stats.errors >= 1  # corrupted datagrams rejected by the CRC
    assert stats.dropped >= 1  # duplicates and the late half of each reordered pair
    assert stats.lost >= injected["loss"] * 0.5
    driver.stop()


def test_fault_flag_disconnect_and_recovery(world: LockedWorld) -> None:
    clock = ManualClock()
    plan = FaultPlan(FaultPlanConfig(faults=[
        FaultSpec(device="insole", kind=FaultKind.DEVICE_FAULT, start_s=0.10, duration_s=0.10),
        FaultSpec(device="insole", kind=FaultKind.DISCONNECT, start_s=0.30, duration_s=0.10),
        FaultSpec(device="insole", kind=FaultKind.STALE, start_s=0.50, duration_s=0.10),
    ]), clock=clock)
    driver = make_driver()
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT,
                          rate_hz=200.0, faults=plan.channel("insole"))
    sender.start()

    def state() -> Health:
        return driver.health(time.monotonic()).health

    try:
        seen = walk_windows(clock, [
            (0.05, "ok", lambda: state() is Health.OK),
            (0.15, "fault", lambda: state() is Health.FAULT),
            (0.25, "fault over", lambda: state() is Health.OK),
            (0.35, "disconnect", lambda: state() is Health.STALE),
            (0.45, "back", lambda: state() is Health.OK),
            (0.55, "stale", lambda: state() is Health.STALE),
            (0.80, "recovered", lambda: state() is Health.OK)])
    finally:
        sender.stop()
        driver.stop()
    assert all(seen.values()), seen
    kinds = [k for k, _ in plan.drain_events()]
    assert kinds.count("fault_start") == 3 and kinds.count("fault_end") == 3


def test_late_duplicate_and_gap_rules() -> None:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext())
    now_ns = time.time_ns()

    def dgram(seq: int) -> bytes:
        return insl.encode(insl.InsolePacket(seq, now_ns, now_ns, insl.FLAG_CLOCK_SYNCED,
                                             np.zeros(101), 0.0, 0.0, 0.0, 0.0))

    for seq in (1, 2, 5, 5, 4, 6):
        driver.handle_datagram(dgram(seq), now_ns, 1.0)
    assert (driver.stats.received, driver.stats.lost, driver.stats.dropped) == (4, 2, 2)
    frame = driver.latest()
    assert frame is not None and frame.meta.seq == 6


def test_sender_main_and_replay(tmp_path) -> None:  # type: ignore[no-untyped-def]
    source = SyntheticGaitSource(LAYOUT)
    cells = np.stack([source.cells_at(p) for p in np.linspace(0, 0.99, 50)])
    path = tmp_path / "trial.npz"
    np.savez(path, t_s=np.arange(50) / 200.0, cells_kpa=cells)
    driver = make_driver()
    try:
        sent = insole_sender_main("127.0.0.1", driver.port, "replay", 200.0, duration_s=0.2,
                                  replay_path=str(path))
        assert sent >= 20
        assert wait_until(lambda: driver.stats.received >= sent - 2)
        assert driver.stats.lost == 0
    finally:
        driver.stop()
    with pytest.raises(InsoleSenderError, match="unknown insole source"):
        insole_sender_main("127.0.0.1", 9, "camera")
    with pytest.raises(InsoleSenderError, match="t_s and cells_kpa"):
        np.savez(tmp_path / "bad.npz", x=np.zeros(3))
        ReplaySource(tmp_path / "bad.npz")


# --- the insole network is an input: every finding of issue 11, on real sockets -----------

def _packet(seq: int, t_ns: int, cells: np.ndarray | None = None, flags: int = insl.FLAG_CLOCK_SYNCED,
            t_send_ns: int | None = None, summary: tuple[float, float, float, float] = (0.0,) * 4
            ) -> bytes:
    cells = np.zeros(101) if cells is None else cells
    return insl.encode(insl.InsolePacket(seq, t_ns, t_ns if t_send_ns is None else t_send_ns, flags,
                                         cells, *summary))


class _Wire:
    """A UDP socket on a chosen loopback address sending to the driver."""

    def __init__(self, port: int, source: str = "127.0.0.1") -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((source, 0))
        self.target = ("127.0.0.1", port)

    def send(self, datagram: bytes) -> None:
        self.sock.sendto(datagram, self.target)

    def close(self) -> None:
        self.sock.close()


def _seen(driver: InsoleUdpDriver) -> int:
    """Datagrams the driver has dealt with (published or refused)."""
    return driver.stats.received + sum(driver.rejected.values())


def _started(params: dict[str, object]) -> InsoleUdpDriver:
    driver = InsoleUdpDriver.from_config("insole", {"port": 0, **params}, DeviceContext())
    driver.start()
    return driver


def test_a_three_cell_datagram_is_a_counted_error_not_a_sample() -> None:
    driver = _started({})
    wire = _Wire(driver.port)
    try:
        now = time.time_ns()
        wire.send(_packet(1, now, cells=np.zeros(3)))  # CRC-valid, the layout has 101
        wire.send(_packet(2, now, cells=np.full(101, 1e4)))  # cells above full scale
        wire.send(_packet(3, now, summary=(float("nan"), 0.0, 0.0, 0.0)))
        wire.send(_packet(4, now, summary=(1e9, 0.0, 0.0, 0.0)))  # Fz beyond every cell at full scale
        wire.send(_packet(5, now))
        assert wait_until(lambda: _seen(driver) == 5)
        assert driver.rejected["content"] == 4 and driver.stats.received == 1
        frame = driver.latest()
        assert frame is not None and frame.meta.seq == 5 and frame.cells_kpa.shape == (101,)
        assert driver.health(time.monotonic()).errors == 4
    finally:
        wire.close()
        driver.stop()


def test_only_the_configured_sender_is_heard() -> None:
    driver = _started({"sender": "127.0.0.1"})
    stranger, insole = _Wire(driver.port, "127.0.0.2"), _Wire(driver.port, "127.0.0.1")
    try:
        now = time.time_ns()
        for seq in range(1, 11):
            stranger.send(_packet(seq + 100, now))
        for seq in range(1, 6):
            insole.send(_packet(seq, now))
        assert wait_until(lambda: _seen(driver) == 15)
        assert driver.rejected["sender"] == 10 and driver.stats.received == 5
        latest = driver.latest()
        assert latest is not None and latest.meta.seq == 5
        assert driver.health(time.monotonic()).errors == 10
    finally:
        stranger.close()
        insole.close()
        driver.stop()


def test_interface_and_sender_config_refusals() -> None:
    from hal.drivers.base import DriverConfigError

    with pytest.raises(DriverConfigError, match="binds every interface"):
        InsoleUdpDriver.from_config("insole", {"host": "0.0.0.0"}, DeviceContext())
    with pytest.raises(DriverConfigError, match="give 'sender'"):
        InsoleUdpDriver.from_config("insole", {"host": "192.168.87.1"}, DeviceContext())
    with pytest.raises(DriverConfigError, match="not an IP address"):
        InsoleUdpDriver.from_config("insole", {"host": "192.168.87.1", "sender": "insole-pc"},
                                    DeviceContext())
    driver = InsoleUdpDriver.from_config("insole", {"host": "192.168.87.1", "sender": "192.168.87.2"},
                                         DeviceContext())
    assert driver.config.sender == "192.168.87.2"


def test_hmac_signed_stream_and_forgeries(tmp_path, world: LockedWorld) -> None:  # type: ignore[no-untyped-def]
    import secrets

    key = secrets.token_bytes(32)
    key_file = tmp_path / "insole.key"
    key_file.write_text(key.hex() + "\n")
    driver = _started({"hmac_key_file": str(key_file)})
    assert driver.authenticated
    sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(world), LAYOUT, rate_hz=200.0,
                          key=key)
    forger = _Wire(driver.port)
    sender.start()
    try:
        assert wait_until(lambda: driver.stats.received >= 20)
        now = time.time_ns()
        forger.send(_packet(10**6, now))  # CRC-valid but unsigned
        forger.send(insl.sign(_packet(10**6 + 1, now), secrets.token_bytes(32)))  # wrong key
        signed = insl.sign(_packet(10**6 + 2, now), key)
        forger.send(signed[:-1] + bytes([signed[-1] ^ 1]))  # one bit of the tag flipped
        assert wait_until(lambda: driver.rejected["auth"] == 3)
        received = driver.stats.received
        assert wait_until(lambda: driver.stats.received >= received + 20)  # the stream goes on
        assert driver.stats.errors == 0 and driver.rejected["jump"] == 0
    finally:
        sender.stop()
        forger.close()
        driver.stop()


def test_hmac_key_sources_and_start_up_errors(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from hal.drivers.base import DriverConfigError

    with pytest.raises(DriverConfigError, match="cannot read"):
        InsoleUdpDriver.from_config("insole", {"hmac_key_file": str(tmp_path / "missing.key")},
                                    DeviceContext())
    with pytest.raises(DriverConfigError, match=r"\$INSOLE_KEY is not set"):
        InsoleUdpDriver.from_config("insole", {"hmac_key_env": "INSOLE_KEY"}, DeviceContext())
    (tmp_path / "short.key").write_text("abcd")
    with pytest.raises(DriverConfigError, match="2 bytes, at least 16"):
        InsoleUdpDriver.from_config("insole", {"hmac_key_file": str(tmp_path / "short.key")},
                                    DeviceContext())
    (tmp_path / "text.key").write_text("my secret password")
    with pytest.raises(DriverConfigError, match="not hex"):
        InsoleUdpDriver.from_config("insole", {"hmac_key_file": str(tmp_path / "text.key")},
                                    DeviceContext())
    with pytest.raises(DriverConfigError, match="not both"):
        InsoleUdpDriver.from_config("insole", {"hmac_key_file": "a", "hmac_key_env": "B"},
                                    DeviceContext())
    with pytest.raises(InsoleSenderError, match="cannot read"):
        insole_sender_main("127.0.0.1", 9, hmac_key_file=str(tmp_path / "missing.key"))
    key = bytes(range(32))
    monkeypatch.setenv("INSOLE_KEY", key.hex())
    driver = _started({"hmac_key_env": "INSOLE_KEY"})
    try:
        sent = insole_sender_main("127.0.0.1", driver.port, duration_s=0.2, hmac_key_env="INSOLE_KEY")
        assert sent >= 5
        assert wait_until(lambda: driver.stats.received >= sent - 2)
        assert driver.rejected["auth"] == 0
    finally:
        driver.stop()


def test_one_spoofed_sequence_number_does_not_drop_the_stream() -> None:
    driver = _started({})
    wire = _Wire(driver.port)
    try:
        now = time.time_ns()
        for seq in range(1, 21):
            wire.send(_packet(seq, now))
        wire.send(_packet(9020, now))  # one packet 9000 ahead (on main: the next 8000 dropped)
        for seq in range(21, 101):
            wire.send(_packet(seq, now))
        assert wait_until(lambda: _seen(driver) == 101)
        assert driver.stats.received == 100 and driver.rejected["jump"] == 1
        assert driver.stats.lost == 0 and driver.resyncs == 0
        latest = driver.latest()
        assert latest is not None and latest.meta.seq == 100
        # A genuine restart (the sender rebooted: seq from 1) is followed after 5 in-order frames.
        for seq in range(1, 11):
            wire.send(_packet(seq, now))
        assert wait_until(lambda: _seen(driver) == 111)
        assert driver.stats.received == 106 and driver.resyncs == 1
        assert driver.rejected["late"] == 4
        latest = driver.latest()
        assert latest is not None and latest.meta.seq == 10
    finally:
        wire.close()
        driver.stop()


def test_implausible_transit_times_never_reach_the_delay_filter() -> None:
    driver = _started({})
    wire = _Wire(driver.port)
    hour_ns = 3600 * 10**9
    try:
        for seq in range(1, 11):
            now = time.time_ns()
            wire.send(_packet(seq, now))
        assert wait_until(lambda: _seen(driver) == 10)
        delay_before = driver.one_way_delay_s
        now = time.time_ns()
        wire.send(_packet(11, now + hour_ns, t_send_ns=now + hour_ns))  # an hour ahead
        wire.send(_packet(12, now - hour_ns, t_send_ns=now - hour_ns))  # an hour late
        wire.send(_packet(13, now - 10**9 * 5, t_send_ns=now))  # held 5 s in the sender
        wire.send(_packet(14, now + 10**9, t_send_ns=now))  # sent before it was scanned
        for seq in range(15, 25):
            now = time.time_ns()
            wire.send(_packet(seq, now))
        assert wait_until(lambda: _seen(driver) == 24)
        assert driver.rejected["time"] == 4 and driver.stats.received == 20
        # On main the filter held -3600 s for 400 samples and every age read 3600 s.
        assert driver.one_way_delay_s == pytest.approx(delay_before, abs=0.05)
        latest = driver.latest()
        assert latest is not None and latest.meta.age_s(latest.meta.t_receive_s) < 0.1
    finally:
        wire.close()
        driver.stop()


def test_unsynced_clock_jump_is_followed_one_forged_stamp_is_not() -> None:
    driver = _started({})
    wire = _Wire(driver.port)
    offset_ns = 50 * 10**9  # the sender's clock runs 50 s behind: fine, unsynced
    try:
        def send(seq: int, shift_ns: int = 0) -> None:
            t = time.time_ns() - offset_ns + shift_ns
            wire.send(_packet(seq, t, flags=0))

        for seq in range(1, 11):
            send(seq)
        send(11, 3600 * 10**9)  # one forged stamp an hour ahead
        for seq in range(12, 16):
            send(seq)
        assert wait_until(lambda: _seen(driver) == 15)
        assert driver.rejected["time"] == 1 and driver.stats.received == 14
        # the sender's clock really steps by 20 s: the sixth frame on is a sample again
        for seq in range(16, 26):
            send(seq, 20 * 10**9)
        assert wait_until(lambda: _seen(driver) == 25)
        assert driver.rejected["time"] == 1 + 4 and driver.stats.received == 14 + 6
    finally:
        wire.close()
        driver.stop()


def test_cli_insole_sender_signs_with_the_key_file_and_names_a_missing_one(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from typer.testing import CliRunner

    from framework.cli import app

    key_file = tmp_path / "insole.key"
    key_file.write_text(bytes(range(16, 48)).hex())
    driver = _started({"hmac_key_file": str(key_file)})
    try:
        result = CliRunner().invoke(app, ["insole-sender", "--port", str(driver.port), "--duration", "0.2",
                                          "--hmac-key-file", str(key_file)])
        assert result.exit_code == 0, result.output
        sent = int(result.output.split()[1])
        assert sent >= 5
        assert wait_until(lambda: driver.stats.received >= sent - 2)
        assert driver.rejected["auth"] == 0
    finally:
        driver.stop()
    missing = CliRunner().invoke(app, ["insole-sender", "--duration", "0.1",
                                       "--hmac-key-file", str(tmp_path / "nope.key")])
    assert missing.exit_code == 2 and "nope.key" in missing.output
    with pytest.raises(InsoleSenderError, match="at least 16"):
        InsoleSender(("127.0.0.1", 9), SyntheticGaitSource(LAYOUT), LAYOUT, key=b"short")


class _CodecOnly(InsoleUdpDriver):
    """The driver with every datagram decoded by the codec (the reference path)."""

    def _decode_expected(self, datagram: bytes) -> None:
        return None


def test_usual_frame_decode_agrees_with_the_codec() -> None:
    """The driver's decode of the usual frame vs the codec, on 3000 seeded datagrams:
    good ones (cells 0 .. 0xFFFF counts, flags, non-finite summaries), then corrupted,
    truncated, extended, other cell counts, other type bits and versions. Where it
    decodes, the same packet (cells bitwise) and the codec's maximum; a driver that
    always takes the codec publishes the same frames with the same counters."""
    rng = np.random.default_rng(20)
    fast = InsoleUdpDriver.from_config("insole", {"port": 0}, DeviceContext())
    slow = _CodecOnly.from_config("insole", {"port": 0}, DeviceContext())
    taken = refused = 0
    t0 = 1_000_000_000
    for seq in range(1, 3001):
        n = 101 if rng.random() < 0.85 else int(rng.choice([0, 3, 100, 102]))
        cells = rng.integers(0, 0x10000, n) * insl.CELL_UNIT_KPA
        if rng.random() < 0.8:
            cells = np.minimum(cells, 60.0)  # most frames within full scale
        summary = (float(rng.uniform(0.0, 800.0)), float(rng.uniform(-20.0, 20.0)),
                   float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.05, 0.05)))
        if rng.random() < 0.05:
            summary = (float(rng.choice([np.nan, np.inf, -np.inf])), *summary[1:])
        t_ns = t0 + seq * 5_000_000
        dgram = bytearray(_packet(seq, t_ns, cells=cells, flags=int(rng.integers(0, 16)), summary=summary))
        kind = rng.random()
        if kind < 0.05:
            dgram[int(rng.integers(len(dgram)))] ^= 1 << int(rng.integers(8))
        elif kind < 0.07:
            del dgram[-int(rng.integers(1, 6)):]
        elif kind < 0.09:
            dgram += b"\0\0"
        elif kind < 0.10:
            dgram[5] = insl.TYPE_CELLS  # type bits say no summary
        elif kind < 0.11:
            dgram[4] = 2  # version
        data = bytes(dgram)
        decoded = fast._decode_expected(data)
        if decoded is not None:
            taken += 1
            packet, cells_max = decoded
            ref = insl.decode(data)
            assert ref.cells_kpa is not None and packet.cells_kpa is not None
            assert (packet.seq, packet.t_sample_ns, packet.t_send_ns, packet.flags) == (
                ref.seq, ref.t_sample_ns, ref.t_send_ns, ref.flags)
            assert np.array_equal([packet.fz_n, packet.my_nm, packet.cop_x_m, packet.cop_y_m],
                                  [ref.fz_n, ref.my_nm, ref.cop_x_m, ref.cop_y_m], equal_nan=True)
            assert packet.cells_kpa.dtype == ref.cells_kpa.dtype == np.float64
            assert packet.cells_kpa.tobytes() == ref.cells_kpa.tobytes()
            assert cells_max == float(ref.cells_kpa.max(initial=0.0))
        else:
            refused += 1
        a = fast.handle_datagram(data, t_ns, t_ns * 1e-9, "127.0.0.1")
        b = slow.handle_datagram(data, t_ns, t_ns * 1e-9, "127.0.0.1")
        assert (a is None) == (b is None)
        if a is not None and b is not None:
            assert a.cells_kpa.tobytes() == b.cells_kpa.tobytes() and a.meta == b.meta
            assert (a.fz_n, a.my_nm, a.cop_x_m, a.cop_y_m, a.saturated) == (
                b.fz_n, b.my_nm, b.cop_x_m, b.cop_y_m, b.saturated)
    assert taken > 2000 and refused > 400
    assert fast.rejected == slow.rejected and fast.rejected["codec"] > 100 and fast.rejected["content"] > 100
    assert (fast.stats.received, fast.stats.lost, fast.stats.errors, fast.stats.dropped) == (
        slow.stats.received, slow.stats.lost, slow.stats.errors, slow.stats.dropped)
    assert fast.stats.received > 800, (fast.rejected, fast.stats.received)
    fast.stop()
    slow.stop()
