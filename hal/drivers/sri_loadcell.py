"""SRI six-axis load cell over CAN, frame layout by config.

Layouts (see :mod:`hal.codecs.sri`): ``m8128`` (a 31-byte packet as a byte
stream in 8-byte frames on ``data_id``) and ``m8123b2`` (three frames on
``data_id`` .. ``data_id + 2``). ``mode: poll`` sends ``request`` to
``request_id`` once per tick (in ``poll``); ``mode: stream`` sends
``stream_start`` once and the cell streams. The wrench is ``C @ raw - offset``
with the calibration matrix ``C`` from config; ``zero()`` takes the current
reading as the offset. [verify] ids and command bytes on the fitted M8131.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, field_validator

from framework.signals import Health, SampleMeta, Wrench
from hal.codecs import sri
from hal.drivers.base import DeviceContext, DriverConfig, StreamingDevice
from hal.interfaces import LoadCell
from hal.transports.can_bus import CanBusConfig, SharedCanBus, acquire_bus, release_bus

_FROZEN_AFTER = 3


class SriLoadCellConfig(DriverConfig):
    can: CanBusConfig = Field(default_factory=lambda: CanBusConfig(channel="loadcell-can"))
    layout: Literal["m8128", "m8123b2"] = "m8123b2"
    mode: Literal["poll", "stream"] = "poll"
    request_id: int = Field(0x080, ge=0, le=0x7FF, description="[verify] 0x080 collides with CANopen SYNC")
    data_id: int = Field(sri.M8123_BASE_ID, ge=0, le=0x7FF)
    request: list[int] = Field(default_factory=lambda: [0x02], description="poll command bytes")
    stream_start: list[int] = Field(default_factory=lambda: [0x03])
    stream_stop: list[int] = Field(default_factory=lambda: [0x04])
    calibration: list[list[float]] = Field(default_factory=lambda: np.eye(6).tolist(),
                                           description="6x6 matrix applied to the raw values")
    zero_on_start: bool = False
    # A six-axis cell for a prosthesis is rated at a few kN / ~100 N m; a reading ten times
    # beyond is a corrupt frame, not a load (the loop must never see it as one).
    max_force_n: float = Field(20_000.0, gt=0.0, le=1e6, description="|Fx|,|Fy|,|Fz| above: frame rejected")
    max_moment_nm: float = Field(1_000.0, gt=0.0, le=1e5, description="|Mx|,|My|,|Mz| above: frame rejected")

    @field_validator("calibration")
    @classmethod
    def _six_by_six(cls, value: list[list[float]]) -> list[list[float]]:
        if len(value) != 6 or any(len(row) != 6 for row in value):
            raise ValueError("calibration must be a 6x6 matrix")
        if not np.all(np.isfinite(np.array(value))):
            raise ValueError("calibration has non-finite entries")
        return value


class SriLoadCellDriver(StreamingDevice[Wrench], LoadCell):
    Config = SriLoadCellConfig
    RECEIVER_THREAD = False  # frames arrive on the shared bus's notifier thread
    config: SriLoadCellConfig

    def __init__(self, name: str, config: SriLoadCellConfig, context: DeviceContext) -> None:
        super().__init__(name, config, context)
        self.matrix = np.array(config.calibration, dtype=np.float64)
        self.offset = np.zeros(6)
        self._raw: np.ndarray | None = None
        self._bus: SharedCanBus | None = None
        self._m8128 = sri.M8128Parser()
        self._m8123 = sri.M8123Assembler(config.data_id)
        self._last_packet_no: int | None = None
        self._fault = ""
        self._frozen = 0
        self.requests = 0

    def _ids(self) -> list[int]:
        if self.config.layout == "m8128":
            return [self.config.data_id]
        return [self.config.data_id + i for i in range(3)]

    def _open(self) -> None:
        self._bus = acquire_bus(self.config.can)
        for can_id in self._ids():
            self._bus.subscribe(can_id, self._on_frame)
        if self.config.mode == "stream":
            self._bus.send(self.config.request_id, bytes(self.config.stream_start))

    def _close(self) -> None:
        if self._bus is None:
            return
        if self.config.mode == "stream":
            self._bus.send(self.config.request_id, bytes(self.config.stream_stop))
        for can_id in self._ids():
            self._bus.unsubscribe(can_id, self._on_frame)
        release_bus(self._bus)
        self._bus = None

    def poll(self, now_s: float) -> None:
        if self._bus is not None and self.config.mode == "poll":
            self._bus.send(self.config.request_id, bytes(self.config.request))
            self.requests += 1

    def zero(self) -> None:
        if self._raw is not None:
            self.offset = self.matrix @ self._raw

    def _fault_reason(self) -> str:
        return self._fault

    def _lost(self) -> int | None:
        if self.config.mode == "poll" and self.requests > 0:
            return max(0, self.requests - self.stats.received - self.stats.errors - 1)
        return None

    def _extra_errors(self) -> int:
        return self._m8128.errors + self._m8123.errors

    def _on_frame(self, can_id: int, data: bytes, timestamp: float) -> None:
        try:
            self._decode(can_id, data)
        except Exception as exc:  # a frame must never take the notifier down: count it
            self.stats.errors += 1
            self._fault = f"load cell frame not understood: {type(exc).__name__}"

    def _decode(self, can_id: int, data: bytes) -> None:
        if self.config.layout == "m8128":
            for packet in self._m8128.feed(data):
                self._accept(packet)
        else:
            sample = self._m8123.feed(can_id, data)
            if sample is not None:
                self._accept(sample)

    def _accept(self, sample: sri.RawSample) -> None:
        now = self._clock()
        raw = np.array(sample.values, dtype=np.float64)
        if not np.all(np.isfinite(raw)):
            self._fault = "load cell sends non-finite values"
            self.stats.errors += 1
            return
        w = self.matrix @ raw - self.offset
        if (not np.all(np.isfinite(w)) or np.max(np.abs(w[:3])) > self.config.max_force_n
                or np.max(np.abs(w[3:])) > self.config.max_moment_nm):
            self._fault = "load cell reading out of range"
            self.stats.errors += 1
            return
        self._fault = ""
        if self.config.layout == "m8128" and self._last_packet_no is not None:
            gap = (sample.packet_no - self._last_packet_no) % 0x10000
            if gap == 0:
                self.stats.dropped += 1
                return
            self.stats.lost += gap - 1 if self.config.mode == "stream" else 0
        self._last_packet_no = sample.packet_no
        # m8123b2 frames carry no counter: bit-identical noisy readings mean a frozen stream.
        if self._raw is not None and np.array_equal(raw, self._raw):
            self._frozen += 1
            if self._frozen >= _FROZEN_AFTER:
                self.stats.dropped += 1
                return
        else:
            self._frozen = 0
        self._raw = raw
        meta = SampleMeta(now, now, sample.packet_no, Health.OK, "")
        self._publish(Wrench(float(w[0]), float(w[1]), float(w[2]), float(w[3]), float(w[4]),
                             float(w[5]), meta), now, now)
        if self.config.zero_on_start and self.stats.received == 1:
            self.zero()
