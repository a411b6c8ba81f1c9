"""3-Space protocol conformance of the IMU emulator, judged by the vendor's own host
library: ``threespace`` 2.0.2.3 (YEI Technology's ThreeSpace API, the test-only
``conformance`` extra) opens the emulator's pseudo-terminal as it opens a sensor's
serial port, runs its own handshake (0xF7 stop, 0xDF firmware date, 0xE6
hardware family, 0xED serial, 0xDE/0xDD response header) and talks to it with
response headers (0xF9) from its reader thread.

Import shims, kept here (the library is from 2015): its package ``__init__`` and
its utils use Python 2 imports (``from threespace_api import *``,
``multiprocessing.forking``), and it calls ``time.clock``, removed in Python 3.8.
Nothing of the library's protocol code is changed.

Against a real sensor: ``PROSTHESIS_YOST_PORT=/dev/ttyACM0`` (see docs/hardware.md)
runs the same checks on it instead of the emulator.
"""

from __future__ import annotations

import importlib.util
import math
import os
import sys
import time
import types
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hal.emulators.world import LockedWorld, RealTimeWorld
from hal.emulators.yost import YostEmulator
from tests.hal.conftest import wait_until
from tests.hal.world_double import WorldDouble

SERIAL = 0x00C0FFEE


def load_threespace() -> types.ModuleType:
    spec = importlib.util.find_spec("threespace")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("threespace is not installed (pip install -e '.[conformance]', as make install does)")
    package = Path(next(iter(spec.submodule_search_locations)))
    sys.modules.setdefault("multiprocessing.forking", types.ModuleType("multiprocessing.forking"))
    modules = {}
    for name in ("threespace_utils", "threespace_api"):  # top-level names, as the library imports them
        if name not in sys.modules:
            module_spec = importlib.util.spec_from_file_location(name, package / f"{name}.py")
            assert module_spec is not None and module_spec.loader is not None
            module = importlib.util.module_from_spec(module_spec)
            sys.modules[name] = module
            module_spec.loader.exec_module(module)
        modules[name] = sys.modules[name]
    return modules["threespace_api"]


@pytest.fixture(scope="module")
def sensor() -> Iterator[tuple[Any, YostEmulator | None, WorldDouble | None]]:
    api = load_threespace()
    patched = not hasattr(time, "clock")
    if patched:
        time.clock = time.perf_counter  # type: ignore[attr-defined]
    real_port = os.environ.get("PROSTHESIS_YOST_PORT")
    emulator = runner = double = None
    if real_port:
        port = real_port
    else:
        double = WorldDouble()
        world = LockedWorld(double)
        runner = RealTimeWorld(world)
        runner.start()
        emulator = YostEmulator(world, link="pty", serial_number=SERIAL)
        emulator.start()
        port = emulator.port
    device = api.TSUSBSensor(com_port=port, baudrate=115200)
    try:
        yield device, emulator, double
    finally:
        device.stopStreaming()
        device.close()
        if emulator is not None:
            emulator.stop()
        if runner is not None:
            runner.stop()
        if patched:
            del time.clock  # type: ignore[attr-defined]


def _world_quat_xyzw(double: WorldDouble | None) -> tuple[float, ...] | None:
    if double is None:
        return None
    pitch = 0.2 * math.sin(double.t)
    return (0.0, math.sin(pitch / 2), 0.0, math.cos(pitch / 2))


def test_handshake_identity_and_header(sensor: tuple[Any, YostEmulator | None, WorldDouble | None]) -> None:
    device, emulator, _double = sensor
    assert device.device_type == "USB"  # from 0xE6 as the library parses it
    assert device.compatibility >= 1  # from the 0xDF firmware date
    firmware = device.getFirmwareVersionString()
    time.strptime(firmware[:9], "%d%b%Y")
    assert device.getHardwareVersionString().startswith("TSS-")
    serial_number = device.getSerialNumber()
    assert serial_number == device.serial_number
    if emulator is not None:
        assert serial_number == SERIAL
        assert emulator.header_bits == 0x47  # success, timestamp, echo, length: the library's choice
        assert emulator.commands[:4] == [0x56, 0xDF, 0xE6, 0xED]


def test_one_shot_reads_and_tare(sensor: tuple[Any, YostEmulator | None, WorldDouble | None]) -> None:
    device, _emulator, double = sensor
    x, y, z, w = device.getUntaredOrientationAsQuaternion()
    assert x * x + y * y + z * z + w * w == pytest.approx(1.0, abs=1e-5)
    expected = _world_quat_xyzw(double)
    if expected is not None:
        assert (x, y, z, w) == pytest.approx(expected, abs=0.01)
    accel = device.getCorrectedAccelerometerVector()
    assert math.sqrt(sum(a * a for a in accel)) == pytest.approx(1.0, abs=0.05)  # g at rest
    assert len(device.getCorrectedGyroRate()) == 3
    assert len(device.getAllCorrectedComponentSensorData()) == 9
    assert len(device.getTaredOrientationAsEulerAngles()) == 3
    assert device.tareWithCurrentOrientation()
    tare = device.getTareAsQuaternion()
    assert tare == pytest.approx((x, y, z, w), abs=0.02)
    tared = device.getTaredOrientationAsQuaternion()
    assert tared[3] == pytest.approx(1.0, abs=1e-3)  # relative to the tare: identity
    assert device.tareWithQuaternion((0.0, 0.0, 0.0, 1.0))  # back to no tare
    assert device.getTareAsQuaternion() == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-6)


def test_failure_is_answered_as_failure(sensor: tuple[Any, YostEmulator | None, WorldDouble | None]) -> None:
    device, emulator, _double = sensor
    if emulator is None:
        pytest.skip("a real sensor implements the raw-data commands")
    failed, _stamp, data = device.writeRead("getRawGyroscopeRate")  # not emulated
    assert failed and data is None
    assert device.getRawGyroscopeRate() is None
    assert device.getSerialNumber() == SERIAL  # framing intact after the failure


def test_streaming_slots_timing_duration_and_delay(
        sensor: tuple[Any, YostEmulator | None, WorldDouble | None]) -> None:
    device, emulator, _double = sensor
    assert device.setStreamingSlots("getTaredOrientationAsQuaternion", "getCorrectedGyroRate",
                                    "getCorrectedAccelerometerVector")
    assert device.getStreamingSlots()[:4] == ["getTaredOrientationAsQuaternion", "getCorrectedGyroRate",
                                             "getCorrectedAccelerometerVector", "null"]
    assert device.setStreamingTiming(5000, 0xFFFFFFFF, 0)
    assert tuple(device.getStreamingTiming()) == (5000, 0xFFFFFFFF, 0)
    assert device.startStreaming()
    packet = device.getLatestStreamData(2.0)
    assert packet is not None
    _stamp, values = packet
    assert len(values) == 10  # 4 + 3 + 3 floats, parsed by the library's own stream parser
    assert math.sqrt(sum(v * v for v in values[:4])) == pytest.approx(1.0, abs=1e-4)
    assert device.stopStreaming()
    # duration: 0.1 s at 2 ms, then the sensor stops by itself
    assert device.setStreamingTiming(2000, 100_000, 0)
    device.clearRecordingData()
    assert device.startStreaming(start_record=True)
    assert wait_until(lambda: len(device.stream_data) > 0, 5.0)
    if emulator is not None:
        assert wait_until(lambda: not emulator.streaming, 5.0)
        count = len(device.stream_data)
        time.sleep(0.05)  # nothing may follow once the duration is over (not a timing assertion)
        assert len(device.stream_data) == count
        assert count <= 100_000 // 2000 + 1  # never more than one packet per interval
    device.stopStreaming()
    # start delay: nothing before 0.2 s
    assert device.setStreamingTiming(2000, 0xFFFFFFFF, 200_000)
    device.clearRecordingData()
    started = time.monotonic()
    assert device.startStreaming(start_record=True)
    assert wait_until(lambda: len(device.stream_data) > 0, 5.0)
    assert time.monotonic() - started >= 0.19  # a delay can only make it later
    device.stopStreaming()
