"""SRI load-cell emulator on CAN: answers poll requests (or streams) with the
world's load-cell reading in the configured layout.

Faults: frame kinds per CAN frame (corruption flips a bit in the payload: the
m8128 checksum must catch it; an m8123b2 frame gets a wrong length),
``device_fault`` sends NaN, ``disconnect`` goes silent, ``stale`` repeats the
last sample.
"""

from __future__ import annotations

import threading
from typing import Literal

from hal.codecs import sri
from hal.faults import FaultChannel, FaultKind, FaultPlan, FaultyLink
from hal.interfaces import WorldSensors
from hal.transports.can_bus import CanBusConfig, SharedCanBus, open_bus
from hal.transports.receiver import ReceiverThread


class SriLoadCellEmulator:
    def __init__(self, world: WorldSensors, can: CanBusConfig, layout: Literal["m8128", "m8123b2"],
                 request_id: int = 0x080, data_id: int = sri.M8123_BASE_ID,
                 request: bytes = b"\x02", stream_start: bytes = b"\x03", stream_stop: bytes = b"\x04",
                 stream_rate_hz: float = 500.0, faults: FaultChannel | None = None,
                 bus: SharedCanBus | None = None) -> None:
        self.world = world
        self._given_bus = bus
        self.can = can
        self.layout = layout
        self.request_id = request_id
        self.data_id = data_id
        self.commands = {request: "poll", stream_start: "start", stream_stop: "stop"}
        self.stream_rate_hz = stream_rate_hz
        self.faults = faults or FaultPlan().channel("load_cell")
        self._bus: SharedCanBus | None = None
        self._links: dict[int, FaultyLink] = {}
        self._packet_no = 0
        self._last: tuple[float, ...] | None = None
        self._streaming = threading.Event()
        self._streamer = ReceiverThread("sri-emulator", self._stream_step)
        self.samples_sent = 0

    def start(self) -> None:
        if self._bus is not None:
            return
        self._bus = self._given_bus or SharedCanBus(self.can, open_bus(self.can))
        ids = [self.data_id] if self.layout == "m8128" else [self.data_id + i for i in range(3)]
        corrupt = None if self.layout == "m8128" else (lambda d: d[:-1])
        self.links = self._links = {i: FaultyLink(self.faults, self._sender(i), corrupt=corrupt) for i in ids}
        self._bus.subscribe(self.request_id, self._on_request)
        self._streamer.start()

    def stop(self) -> None:
        self._streamer.request_stop()
        self._streaming.set()  # wake the streamer
        self._streamer.stop()
        self._streaming.clear()
        if self._bus is not None:
            if self._given_bus is None:
                self._bus.close()
            else:
                self._bus.unsubscribe(self.request_id, self._on_request)
            self._bus = None

    def _sender(self, can_id: int):  # type: ignore[no-untyped-def]
        def transmit(data: bytes) -> None:
            if self._bus is not None:
                self._bus.send(can_id, data)
        return transmit

    def _on_request(self, can_id: int, data: bytes, timestamp: float) -> None:
        command = self.commands.get(data)
        if command == "poll":
            self.send_sample()
        elif command == "start":
            self._streaming.set()
        elif command == "stop":
            self._streaming.clear()

    def _stream_step(self) -> None:
        self._streaming.wait(0.1)
        if self._streaming.is_set() and not self._streamer.stopping:
            self.send_sample()
            self._streamer.wait(1.0 / self.stream_rate_hz)

    def send_sample(self) -> None:
        for link in self._links.values():
            link.flush()
        states = self.faults.states()
        if FaultKind.DISCONNECT in states:
            return
        if FaultKind.STALE in states and self._last is not None:
            values = self._last
        elif FaultKind.DEVICE_FAULT in states:
            values = (float("nan"),) * 6
            self._packet_no += 1
        else:
            _t, wrench = self.world.load_cell_reading()
            values = tuple(float(v) for v in wrench)
            self._last = values
            self._packet_no += 1
        if self.layout == "m8128":
            link = self._links[self.data_id]
            for frame in sri.split_frames(sri.encode_m8128(self._packet_no, values)):
                link.send(frame)
        else:
            for offset, payload in sri.encode_m8123b2(values):
                self._links[self.data_id + offset].send(payload)
        self.samples_sent += 1
