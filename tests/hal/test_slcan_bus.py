"""Our SLCAN bus (hal.transports.slcan) over a real pseudo-terminal, against the
SLCAN adapter emulator (whose bus is what the device emulators sit on)."""

from __future__ import annotations

import os
from collections.abc import Iterator

import can
import pytest

from hal.codecs import slcan as codec
from hal.emulators.slcan_gateway import SlcanGateway
from hal.transports.can_bus import CanBusConfig, acquire_bus, open_bus, release_bus
from hal.transports.serial_port import open_pty_pair
from hal.transports.slcan import SlcanBus
from tests.hal.conftest import wait_until


@pytest.fixture(params=["pty", "tcp", "unix"])
def gateway(request: pytest.FixtureRequest) -> Iterator[SlcanGateway]:
    gw = SlcanGateway(link=request.param)
    gw.start()
    yield gw
    gw.stop()


def _heard(gateway: SlcanGateway, ids: range) -> list[tuple[int, bytes]]:
    heard: list[tuple[int, bytes]] = []
    for can_id in ids:
        gateway.bus.subscribe(can_id, lambda i, data, _t: heard.append((i, data)))
    return heard


def test_frames_cross_both_ways_in_order(gateway: SlcanGateway) -> None:
    bus = open_bus(CanBusConfig(interface="slcan_chunked", channel=gateway.port))
    heard = _heard(gateway, range(0x200, 0x232))
    try:
        assert isinstance(bus, SlcanBus)
        # the adapter acknowledged C, S8 and O with a bare CR each
        assert wait_until(lambda: bus.recv(0.01) is None and bus.parser.acks >= 3)
        for i in range(50):
            bus.send(can.Message(arbitration_id=0x200 + i, data=bytes([i, 0xA5]), is_extended_id=False))
        assert wait_until(lambda: len(heard) == 50)
        assert heard == [(0x200 + i, bytes([i, 0xA5])) for i in range(50)]
        for i in range(200):  # a burst: many lines per read
            gateway.bus.send(0x180 + i % 8, i.to_bytes(4, "little"))
        back = [bus.recv(1.0) for _ in range(200)]
        assert [bytes(m.data) for m in back if m] == [i.to_bytes(4, "little") for i in range(200)]
        assert [m.arbitration_id for m in back if m] == [0x180 + i % 8 for i in range(200)]
        assert bus.recv(0.02) is None
        assert bus.parser.rejected == 0 and bus.parser.frames == 200
        assert gateway.frames_in == 50 and gateway.parser.rejected == 3  # C, S8, O
        assert gateway.port.startswith({"tcp": "socket://127.0.0.1:", "unix": "unix:///",
                                        "pty": "/dev/"}[gateway.link.kind])
    finally:
        bus.shutdown()


def test_shared_bus_notifier_dispatches_by_id(gateway: SlcanGateway) -> None:
    shared = acquire_bus(CanBusConfig(interface="slcan_chunked", channel=gateway.port))
    seen: list[tuple[int, bytes]] = []
    try:
        shared.subscribe(0x181, lambda can_id, data, _t: seen.append((can_id, data)))
        # over TCP the gateway drops what it sends before it has accepted the bus's connection
        assert wait_until(lambda: gateway.link.kind == "pty" or gateway.link.clients > 0)
        for i in range(30):
            gateway.bus.send(0x181 if i % 3 else 0x182, bytes([i]))
        assert wait_until(lambda: len(seen) == 20)
        assert seen == [(0x181, bytes([i])) for i in range(30) if i % 3]
    finally:
        release_bus(shared)


def test_send_never_blocks_when_nobody_reads() -> None:
    # python-can's slcan drains (tcdrain) after every frame: with no reader on the
    # master side that call never returns. Ours refuses frames once the pty is full.
    pty = open_pty_pair()
    bus = SlcanBus(pty.slave_path)
    try:
        sent = refused = 0
        for _ in range(20_000):
            try:
                bus.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
                sent += 1
            except can.CanOperationError as exc:
                assert "transmit buffer full" in str(exc)
                refused += 1
        assert sent > 100 and refused > 0 and sent + refused == 20_000
        assert bus.tx_refused == refused
        # what did go out is whole lines: the master reads the open commands then frames
        data = b""
        while len(data) < 3000:
            data += os.read(pty.master_fd, 4096)
        parser = codec.SlcanStreamParser()
        frames = parser.feed(data)
        assert len(frames) >= 100 and parser.rejected == 3  # C, S8, O are commands, not frames
        assert {(f.can_id, f.data) for f in frames} == {(0x201, bytes(8))}
    finally:
        bus.shutdown()
        pty.close()


def test_bad_arguments_are_named() -> None:
    with pytest.raises(can.CanInitializationError, match="bitrate 123"):
        SlcanBus("/dev/null", bitrate=123)
    with pytest.raises(can.CanInitializationError, match="cannot open /nonexistent"):
        SlcanBus("/nonexistent/tty")
    pty = open_pty_pair()
    bus = SlcanBus(pty.slave_path)
    try:
        with pytest.raises(can.CanOperationError, match="at most 8"):
            bus.send(_nine_byte_message())
    finally:
        bus.shutdown()
        pty.close()


def _nine_byte_message() -> can.Message:
    msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    msg.data = bytearray(9)  # python-can checks on construction only
    return msg


def test_tcp_adapter_serves_a_new_client_after_the_first_leaves() -> None:
    gateway = SlcanGateway(link="tcp")
    gateway.start()
    heard = _heard(gateway, range(0x300, 0x302))
    try:
        for round_ in range(2):  # the driver reopens the adapter, as after a USB replug
            bus = SlcanBus(gateway.port)
            bus.send(can.Message(arbitration_id=0x300 + round_, data=bytes([round_]), is_extended_id=False))
            assert wait_until(lambda count=round_ + 1: len(heard) == count)  # type: ignore[misc]
            bus.shutdown()
        assert heard == [(0x300, b"\x00"), (0x301, b"\x01")]
        assert wait_until(lambda: gateway.link.clients == 2)
    finally:
        gateway.stop()


def test_unix_link_lives_in_a_private_directory_and_is_removed() -> None:
    """The emulated adapters' Unix socket: in a directory only this user can enter, the
    bus refuses a path that is not absolute or not there, and closing removes both."""
    import os
    import stat

    from hal.transports import TransportError
    from hal.transports.stream_link import ServerLink, parse_unix_url

    link = ServerLink("unix")
    path = parse_unix_url(link.address)
    folder = os.path.dirname(path)
    assert stat.S_IMODE(os.stat(folder).st_mode) == 0o700 and stat.S_ISSOCK(os.stat(path).st_mode)
    with pytest.raises(TransportError, match="absolute path"):
        parse_unix_url("unix://relative.sock")
    # both ends ask for a send buffer of seconds of frames (as TCP loopback holds), within
    # what this kernel allows
    import socket
    from pathlib import Path

    from hal.transports.stream_link import UNIX_SNDBUF

    wmem_max = int(Path("/proc/sys/net/core/wmem_max").read_text())
    bus = SlcanBus(link.address)
    assert wait_until(lambda: (link.wait(0.01) or True) and link.clients == 1)
    want = 2 * min(UNIX_SNDBUF, wmem_max)  # Linux doubles the value asked for
    assert bus._sock is not None and bus._sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) == want
    assert link._client is not None and link._client.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF) == want
    bus.shutdown()
    link.close()
    assert not os.path.exists(path) and not os.path.exists(folder)
    with pytest.raises(can.CanInitializationError, match="cannot open unix://"):
        SlcanBus(f"unix://{path}")
