"""Per-transport latency, emulator send -> the loop's snapshot, and the
read+write share of a tick, with the real drivers and emulators in one
process (a light deterministic world, so the plant does not compete).

Baseline (same run): a thread handing a timestamp to a single-slot mailbox
that the same 166 Hz loop snapshots - the floor any transport adds to.
Prints one JSON object.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from framework.insole_sender import InsoleSender
from hal.codecs.cia402 import TorqueScale
from hal.drivers.base import DeviceContext
from hal.drivers.elmo import ElmoDrive
from hal.drivers.insole_udp import InsoleUdpDriver
from hal.drivers.sri_loadcell import SriLoadCellDriver
from hal.drivers.yost_imu import YostImuDriver
from hal.emulators.cia402_drive import Cia402DriveEmulator
from hal.emulators.insole import WorldInsoleSource
from hal.emulators.slcan_gateway import SlcanGateway
from hal.emulators.sri_loadcell import SriLoadCellEmulator
from hal.emulators.world import LockedWorld, RealTimeWorld
from hal.emulators.yost import YostEmulator
from hal.faults import FaultPlan
from hal.interfaces import Device
from hal.transports.can_bus import CanBusConfig

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from tests.hal.world_double import WorldDouble

RATE_HZ = 166.0
DURATION_S = 6.0
SCALE = TorqueScale(330.0, 120.0, 0.8, 8000)


def _recorder(times: list[float]) -> Callable[[bytes], None]:
    return lambda _data: times.append(time.perf_counter())


def _pcts(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    arr = np.array(values) * 1e6
    return {"n": len(values), "p50_us": round(float(np.percentile(arr, 50)), 1),
            "p99_us": round(float(np.percentile(arr, 99)), 1)}


def _seq(device: Device) -> int:
    frame = getattr(device, "latest")()  # noqa: B009 - every device kind has latest()
    return int(frame.meta.seq) if frame is not None else 0


def main() -> None:
    world = LockedWorld(WorldDouble())
    runner = RealTimeWorld(world)
    plan = FaultPlan()
    ctx = DeviceContext(clock=time.perf_counter, stale_after_s=0.05)
    sends: dict[str, list[float]] = {}
    parts: list[Any] = []
    devices: dict[str, Device] = {}

    def drive(label: str, can: CanBusConfig, emu_can: CanBusConfig, node: int) -> None:
        emulator = Cia402DriveEmulator(world, "knee" if node == 1 else "ankle", node, emu_can, SCALE,
                                       plan.channel(label))
        emulator.start()
        sends[label] = []
        emulator.links[0x280 + node].observer = _recorder(sends[label])
        parts.append(emulator)
        params = {"can": can.model_dump(), "node_id": node, "joint": emulator.joint,
                  "rated_torque_mnm": 330.0, "gear_ratio": 120.0, "efficiency": 0.8,
                  "counts_per_rev": 8000, "controller_node_id": 100 + node}
        devices[label] = ElmoDrive.from_config(label, params, ctx)

    runner.start()
    virtual = CanBusConfig(interface="virtual", channel="bench-drives")
    drive("can_virtual", virtual, virtual, 1)
    gateway = SlcanGateway(CanBusConfig(interface="virtual", channel="bench-slcan"))
    gateway.start()
    parts.append(gateway)
    drive("can_slcan_pty", CanBusConfig(interface="slcan", channel=gateway.port,
                                        options={"sleep_after_open": 0.0}),
          CanBusConfig(interface="virtual", channel="bench-slcan"), 2)

    cell_can = CanBusConfig(interface="virtual", channel="bench-cell")
    cell_emu = SriLoadCellEmulator(world, cell_can, "m8123b2", 0x0F0, 0x291, faults=plan.channel("lc"))
    cell_emu.start()
    sends["load_cell_virtual"] = []
    cell_emu.links[0x293].observer = _recorder(sends["load_cell_virtual"])
    parts.append(cell_emu)
    devices["load_cell_virtual"] = SriLoadCellDriver.from_config(
        "load_cell_virtual", {"can": cell_can.model_dump(), "request_id": 0x0F0}, ctx)

    yost = YostEmulator(world, plan.channel("imu"))
    yost.start()
    sends["imu_serial_pty"] = []
    yost.link.observer = _recorder(sends["imu_serial_pty"])
    parts.append(yost)
    devices["imu_serial_pty"] = YostImuDriver.from_config("imu_serial_pty", {"port": yost.port}, ctx)

    insole = InsoleUdpDriver.from_config("insole_udp", {"port": 0}, ctx)
    insole.start()
    sender = InsoleSender(("127.0.0.1", insole.port), WorldInsoleSource(world),
                          insole_layout(InsoleGeometry()), 200.0, faults=plan.channel("insole"),
                          poll_factor=4.0)
    sends["insole_udp"] = []
    assert sender.link is not None
    sender.link.observer = _recorder(sends["insole_udp"])
    sender.start()
    parts.append(sender)
    devices["insole_udp"] = insole

    for device in devices.values():
        device.start()
    for device in devices.values():
        if isinstance(device, ElmoDrive):
            device.enable()
    for label in sends:  # latency pairs count from here: drop set-up traffic
        sends[label].clear()
    base = {label: len(sends[label]) for label in sends}
    seq0 = {label: _seq(d) for label, d in devices.items()}

    baseline_times: list[float] = []
    baseline_box: list[float | None] = [None]
    stop = threading.Event()

    def baseline_thread() -> None:
        while not stop.wait(0.00133):
            baseline_box[0] = time.perf_counter()

    threading.Thread(target=baseline_thread, daemon=True).start()

    latency: dict[str, list[float]] = {label: [] for label in devices}
    last_seq = dict(seq0)
    io_us: list[float] = []
    last_baseline: float | None = None
    period = 1.0 / RATE_HZ
    t0 = time.perf_counter()
    for k in range(int(DURATION_S * RATE_HZ)):
        deadline = t0 + k * period
        while time.perf_counter() < deadline:
            time.sleep(0.0002)
        a = time.perf_counter()
        snapshot: dict[str, Any] = {}
        for label, device in devices.items():
            device.poll(a)
            snapshot[label] = getattr(device, "latest")()  # noqa: B009 - every kind has latest()
        now = time.perf_counter()
        for label, frame in snapshot.items():
            if frame is None:
                continue
            seq = frame.meta.seq
            index = seq - seq0[label] - 1 + base[label]
            if seq == last_seq[label]:
                continue
            if label == "imu_serial_pty":
                # bytes in flight break the k-th send <-> seq k pairing on a stream; the
                # device stamp mapped onto this clock is the send time up to the minimum transit
                latency[label].append(now - frame.meta.t_sample_s)
            elif 0 <= index < len(sends[label]):
                latency[label].append(now - sends[label][index])
            last_seq[label] = seq
        b = time.perf_counter()
        for device in devices.values():
            if isinstance(device, ElmoDrive):
                device.command_torque(0.0, b)
        c = time.perf_counter()
        io_us.append(((b - a) + (c - b)) * 1e6)
        stamp = baseline_box[0]
        if stamp is not None and stamp != last_baseline:
            baseline_times.append(time.perf_counter() - stamp)
            last_baseline = stamp
    stop.set()
    health = {label: d.health(time.perf_counter()).health.name for label, d in devices.items()}
    for device in devices.values():
        device.stop()
    for part in reversed(parts):
        part.stop()
    runner.stop()

    io = np.array(io_us)
    result = {
        "bench": "hal_latency",
        "rate_hz": RATE_HZ,
        "duration_s": DURATION_S,
        "baseline_mailbox": _pcts(baseline_times),
        "transports": {label: _pcts(values) for label, values in latency.items()},
        "read_write_us": {"p50": round(float(np.percentile(io, 50)), 1),
                          "p99": round(float(np.percentile(io, 99)), 1)},
        "read_write_share_of_tick": {"p50": round(float(np.percentile(io, 50)) * 1e-6 * RATE_HZ, 4),
                                     "p99": round(float(np.percentile(io, 99)) * 1e-6 * RATE_HZ, 4)},
        "health_at_end": health,
        "note": "CAN feedback is answered on the SYNC sent after the write and the load cell on the "
                "request sent in poll, so both reach the next tick's snapshot: about one period",
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
