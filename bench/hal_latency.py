"""Per-transport latency, emulator send -> the loop's snapshot, and the
read+write share of a tick, with the real drivers and emulators in one
process (a light deterministic world, so the plant does not compete).

Transports: CAN on python-can's ``virtual`` bus; SLCAN to an adapter emulator
over a pty with python-can's own ``slcan`` interface (byte-per-call reads,
drain on every send: the path the emulated mode used before) and with ours
(``slcan_chunked``) over a pty and over TCP on 127.0.0.1; the SRI load cell
over SLCAN/TCP; the Yost stream over a pty and over TCP; INSL over UDP.

Baseline (same run): a thread handing a timestamp to a single-slot mailbox
that the same 166 Hz loop snapshots - the floor any transport adds to.
``--priority N`` runs the whole bench SCHED_FIFO (as the emulated trial does).

``emulated_mode``: the emulated HAL as the loop opens it (``hal.open``: the
child process with the simulated world, the real drivers over SLCAN/TCP,
serial/TCP and UDP) ticked at the config's rate for ``--trial-s`` seconds:
per-device samples, receive rate and sample -> snapshot latency. These are the
numbers the tests no longer assert (a loaded machine changes them, not the
behaviour). ``--quick`` (<= 15 s): shorter runs. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from hal.codecs import insole_udp as insl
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
from hal.insole_sender import InsoleSender
from hal.interfaces import Device
from hal.transports.can_bus import SLCAN_CHUNKED, CanBusConfig, SharedCanBus
from tests.hal.world_double import WorldDouble

RATE_HZ = 166.0
DURATION_S = 6.0
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]
SCALE = TorqueScale(330.0, 120.0, 0.8, 8000)
#: What the emulated HAL uses (hal/build.py): the read+write share is over these.
EMULATED_SET = ("can_slcan_tcp", "load_cell_slcan_tcp", "imu_serial_tcp", "insole_udp")


def _recorder(times: list[float]) -> Callable[[bytes], None]:
    return lambda _data: times.append(time.perf_counter())


def _pcts(values: list[float] | np.ndarray, scale: float = 1e6) -> dict[str, float]:
    if len(values) == 0:
        return {"n": 0}
    arr = np.asarray(values) * scale
    return {"n": len(arr), "p50_us": round(float(np.percentile(arr, 50)), 1),
            "p99_us": round(float(np.percentile(arr, 99)), 1)}


class Rig:
    """Emulators and drivers, wired per transport."""

    def __init__(self) -> None:
        self.world = LockedWorld(WorldDouble())
        self.runner = RealTimeWorld(self.world)
        self.plan = FaultPlan()
        self.ctx = DeviceContext(clock=time.perf_counter, stale_after_s=0.05)
        self.sends: dict[str, list[float]] = {}
        self.insole_sent_at: dict[int, float] = {}
        self.parts: list[Any] = []
        self.devices: dict[str, Device] = {}

    def gateway(self, link: str) -> SlcanGateway:
        gateway = SlcanGateway(link=link)  # type: ignore[arg-type]
        gateway.start()
        self.parts.append(gateway)
        return gateway

    def drive(self, label: str, node: int, can: CanBusConfig, bus: SharedCanBus | None = None) -> None:
        joint = "knee" if node % 2 else "ankle"
        emulator = Cia402DriveEmulator(self.world, joint, node, can, SCALE, self.plan.channel(label),
                                       bus=bus)
        emulator.start()
        self.sends[label] = []
        emulator.links[0x280 + node].observer = _recorder(self.sends[label])
        self.parts.append(emulator)
        params = {"can": can.model_dump(), "node_id": node, "joint": joint, "rated_torque_mnm": 330.0,
                  "gear_ratio": 120.0, "efficiency": 0.8, "counts_per_rev": 8000,
                  "controller_node_id": 100 + node}
        self.devices[label] = ElmoDrive.from_config(label, params, self.ctx)

    def load_cell(self, label: str, can: CanBusConfig, bus: SharedCanBus | None = None) -> None:
        emulator = SriLoadCellEmulator(self.world, can, "m8123b2", 0x0F0, 0x291,
                                       faults=self.plan.channel(label), bus=bus)
        emulator.start()
        self.sends[label] = []
        emulator.links[0x293].observer = _recorder(self.sends[label])
        self.parts.append(emulator)
        self.devices[label] = SriLoadCellDriver.from_config(
            label, {"can": can.model_dump(), "request_id": 0x0F0}, self.ctx)

    def imu(self, label: str, link: str) -> None:
        emulator = YostEmulator(self.world, self.plan.channel(label), link)  # type: ignore[arg-type]
        emulator.start()
        self.sends[label] = []
        emulator.link.observer = _recorder(self.sends[label])
        self.parts.append(emulator)
        self.devices[label] = YostImuDriver.from_config(label, {"port": emulator.port}, self.ctx)

    def insole(self, label: str) -> None:
        driver = InsoleUdpDriver.from_config(label, {"port": 0}, self.ctx)
        driver.bind()
        sender = InsoleSender(("127.0.0.1", driver.port), WorldInsoleSource(self.world),
                              insole_layout(InsoleGeometry()), 200.0, faults=self.plan.channel(label),
                              poll_factor=4.0)
        self.sends[label] = []
        assert sender.link is not None
        # INSL carries its sequence number: pair by it (the sender may skip a world scan)
        sent_at = self.insole_sent_at

        def observe(data: bytes) -> None:
            sent_at[insl.decode(data).seq] = time.perf_counter()

        sender.link.observer = observe
        sender.start()
        self.parts.append(sender)
        self.devices[label] = driver

    def build(self) -> None:
        self.runner.start()
        self.drive("can_virtual", 1, CanBusConfig(interface="virtual", channel="bench-drives"))
        pty_old = self.gateway("pty")
        self.drive("can_slcan_pty_pythoncan", 2, CanBusConfig(
            interface="slcan", channel=pty_old.port, options={"sleep_after_open": 0.0}), pty_old.bus)
        pty = self.gateway("pty")
        self.drive("can_slcan_pty", 3, CanBusConfig(interface=SLCAN_CHUNKED, channel=pty.port), pty.bus)
        tcp = self.gateway("tcp")
        self.drive("can_slcan_tcp", 4, CanBusConfig(interface=SLCAN_CHUNKED, channel=tcp.port), tcp.bus)
        cell = self.gateway("tcp")
        self.load_cell("load_cell_slcan_tcp", CanBusConfig(interface=SLCAN_CHUNKED, channel=cell.port),
                       cell.bus)
        self.imu("imu_serial_pty", "pty")
        self.imu("imu_serial_tcp", "tcp")
        self.insole("insole_udp")
        for device in self.devices.values():
            device.start()
        for device in self.devices.values():
            if isinstance(device, ElmoDrive):
                device.enable()

    def stop(self) -> dict[str, str]:
        health = {label: d.health(time.perf_counter()).health.name for label, d in self.devices.items()}
        for device in self.devices.values():
            device.stop()
        for part in reversed(self.parts):
            part.stop()
        self.runner.stop()
        return health


def _seq(device: Device) -> int:
    frame = getattr(device, "latest")()  # noqa: B009 - every device kind has latest()
    return int(frame.meta.seq) if frame is not None else 0


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) of each thread of this process, by Python thread name
    (``tid<n>`` for threads Python did not start)."""
    tick = os.sysconf("SC_CLK_TCK")
    names = {t.native_id: t.name for t in threading.enumerate()}
    out: dict[str, float] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue  # the thread ended
        name = names.get(int(tid), f"tid{tid}")
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _layer_io(layer: Any, services: Any, rate_hz: float, n: int, spin: bool = False) -> dict[str, Any]:
    """Tick ``layer`` on the wall clock at ``rate_hz``: per tick the time of the whole
    device set's read (``layer.read``) and write (``layer.write``), and the lateness.
    ``spin``: busy-wait the whole period instead of sleeping most of it (nothing else runs
    on this CPU between ticks: the caches stay the loop's, as on an isolated CPU)."""
    from framework.signals import JointCommand

    period = 1.0 / rate_hz
    lateness = np.zeros(n)
    read_us = np.zeros(n)
    write_us = np.zeros(n)
    frame = None
    clock = time.perf_counter
    cpu0 = _thread_cpu_s()
    t0 = clock() + period
    for k in range(n):
        deadline = t0 + k * period
        ahead = deadline - clock()  # read once: a preemption between two reads made it negative
        if ahead > 0.0003 and not spin:
            time.sleep(ahead - 0.0002)
        while clock() < deadline:  # spin the rest, as the scheduler does
            pass
        a = clock()
        lateness[k] = a - deadline
        frame = layer.read(k * period)
        b = clock()
        layer.write(JointCommand(k * period, {"knee": 0.0, "ankle": 0.0}))
        c = clock()
        read_us[k], write_us[k] = (b - a) * 1e6, (c - b) * 1e6
        services.step((k + 1) * period)
    wall_s = clock() - t0 + period
    cpu1 = _thread_cpu_s()
    io = read_us + write_us
    # per thread of this process over the ticks (the main thread's includes the spin-wait)
    threads = {name: round((cpu - cpu0.get(name, 0.0)) * 1e3) for name, cpu in cpu1.items()}
    return {"frame": frame, "lateness_s": lateness, "threads_cpu_ms": threads,
            "threads_wall_s": round(wall_s, 2),
            "read_write_us": {"p50": round(float(np.percentile(io, 50)), 1),
                              "p99": round(float(np.percentile(io, 99)), 1),
                              "p99.9": round(float(np.percentile(io, 99.9)), 1)},
            "read_us": {"p50": round(float(np.percentile(read_us, 50)), 1),
                        "p99": round(float(np.percentile(read_us, 99)), 1)},
            "write_us": {"p50": round(float(np.percentile(write_us, 50)), 1),
                         "p99": round(float(np.percentile(write_us, 99)), 1)}}


def standin_floor(rate_hz: float, n: int) -> dict[str, Any]:
    """Same-run floor: the bench-stand HAL (two in-process joints, no transport) ticked
    the same way: what the layer's own Python costs with no device behind it."""
    import hal
    from framework.config.loader import load_config
    from framework.services import ServiceSet

    config = load_config(ROOT / "configs/bench_stand.yaml", [f"scheduler.rate_hz={rate_hz}"])
    services = ServiceSet()
    layer = hal.open(config, services)
    services.start()
    layer.start()
    try:
        result = _layer_io(layer, services, rate_hz, n)
    finally:
        layer.stop()
        services.stop()
    return {k: v for k, v in result.items() if k.endswith("_us")}


def emulated_mode(duration_s: float, rate_hz: float | None = None, spin: bool = False) -> dict[str, Any]:
    """The emulated HAL through hal.open, ticked on the wall clock as the scheduler does:
    the whole device set's read + write per tick (``read_write_us``), and the
    bench-stand HAL ticked the same way beside it (``floor_standin``)."""
    import hal
    from framework.config.loader import load_config
    from framework.services import ServiceSet

    overrides = [f"scheduler.rate_hz={rate_hz}"] if rate_hz else []
    config = load_config(ROOT / "configs/emulated_rubber_floor.yaml", overrides)
    services = ServiceSet()
    t_open = time.perf_counter()
    layer = hal.open(config, services)
    services.start()
    layer.start()
    opened_s = time.perf_counter() - t_open
    n = int(duration_s * config.scheduler.rate_hz)
    try:
        io = _layer_io(layer, services, config.scheduler.rate_hz, n)
        spun = _layer_io(layer, services, config.scheduler.rate_hz, n, spin=True) if spin else None
        _events, stops = services.drain()
        report = layer.latency_report()
    finally:
        layer.stop()
        services.stop()
    frame, lateness = io["frame"], io["lateness_s"]
    floor = standin_floor(config.scheduler.rate_hz, n)
    devices = {h.name: {"received": h.received, "lost": h.lost, "errors": h.errors,
                        "rate_hz": round(h.rate_hz, 1), "health": h.health.name}
               for h in (frame.devices if frame is not None else ())}
    return {"config": "configs/emulated_rubber_floor.yaml", "rate_hz": config.scheduler.rate_hz,
            "ticks": n, "duration_s": duration_s, "open_and_start_s": round(opened_s, 2),
            "tick_lateness_us": _pcts(lateness), "devices": devices, "latency_ms": report,
            "read_write_us": io["read_write_us"], "read_us": io["read_us"], "write_us": io["write_us"],
            "threads_cpu_ms": io["threads_cpu_ms"], "threads_wall_s": io["threads_wall_s"],
            "floor_standin": floor, "target_read_write_us_p99": 150.0,
            **({"spin": {k: v for k, v in spun.items() if k.endswith("_us")}} if spun else {}),
            "stop_requests": [s.kind for s in stops]}


def decode_ab(duration_s: float, rate_hz: float | None = None) -> dict[str, Any]:
    """In place A/B of the loop's decoders in the emulated mode (``hal.open``, ticked as
    :func:`emulated_mode` does): each call of a decoder alternates between this code's
    path and the reference it replaced, and is timed where the loop makes it (``cold``:
    the tick's first run of that code after the loop's sleep) and again at once on a copy
    of the decoder's state with the same bytes (``warm``). SLCAN: the compiled scan vs the
    regular expression per line; IMU: the default stream's in-buffer parse vs the codec's
    parser; insole: the driver's decode of the usual frame vs the codec's decode and
    ``cells.max``. Both paths return the same (tests/hal); this measures only time. Then
    the same ticks with every device's poll a no-op (``read_write_us_without_receive``);
    ``read_write_us`` of the A/B ticks includes the A/B's copies and second calls."""
    import copy

    import hal
    from framework.config.loader import load_config
    from framework.services import ServiceSet
    from hal.codecs import yost
    from hal.drivers import yost_imu
    from hal.transports.slcan import SlcanParser

    times: dict[str, list[float]] = {}
    clock = time.perf_counter
    flips = {"slcan": 0, "imu": 0, "insole": 0}

    def timed(kind: str, new: Callable[[Any], Any], old: Callable[[Any], Any], state: Any) -> Any:
        flips[kind] ^= 1
        path, run = ("new", new) if flips[kind] else ("reference", old)
        twin = copy.deepcopy(state)
        a = clock()
        result = run(state)
        b = clock()
        run(twin)
        c = clock()
        times.setdefault(f"{kind}.{path}.cold", []).append(b - a)
        times.setdefault(f"{kind}.{path}.warm", []).append(c - b)
        return result

    slcan_new = SlcanParser.feed_frames

    def feed_frames(self: SlcanParser, chunk: bytes, stamp: float) -> list[tuple[int, bytes, float]]:
        return timed("slcan", lambda p: slcan_new(p, chunk, stamp),
                     lambda p: [(i, d, stamp) for i, d in p.feed_standard_reference(chunk)], self)

    imu_new = yost_imu._StreamParser.feed

    def imu_feed(self: yost_imu._StreamParser, chunk: bytes) -> list[yost.StreamSample]:
        return timed("imu", lambda p: imu_new(p, chunk),
                     lambda p: yost.StreamParser.feed(p, chunk), self)

    overrides = [f"scheduler.rate_hz={rate_hz}"] if rate_hz else []
    config = load_config(ROOT / "configs/emulated_rubber_floor.yaml", overrides)
    services = ServiceSet()
    layer = hal.open(config, services)
    services.start()
    layer.start()
    insole = layer.insole
    assert isinstance(insole, InsoleUdpDriver)
    insole_new = insole._decode_expected

    def insole_reference(datagram: bytes) -> tuple[insl.InsolePacket, float] | None:
        packet = insl.decode(datagram)
        assert packet.cells_kpa is not None
        return packet, float(packet.cells_kpa.max(initial=0.0))

    def insole_decode(datagram: bytes) -> tuple[insl.InsolePacket, float] | None:
        return timed("insole", lambda d: insole_new(d), lambda d: insole_reference(d),
                     datagram)

    setattr(SlcanParser, "feed_frames", feed_frames)  # noqa: B010 - patched for the bench only
    setattr(yost_imu._StreamParser, "feed", imu_feed)  # noqa: B010
    insole._decode_expected = insole_decode  # type: ignore[method-assign]
    n = int(duration_s * config.scheduler.rate_hz)
    try:
        times.clear()
        with_receive = _layer_io(layer, services, config.scheduler.rate_hz, n)
        # The same layer with every device's poll a no-op: read + write without any receive
        # work (what a receiver process could at best take out of the tick; the devices go
        # stale, so health takes its longer stale path: an upper bound of that floor).
        for device in layer.devices():
            device.poll = lambda now_s: None  # type: ignore[method-assign]
        without_receive = _layer_io(layer, services, config.scheduler.rate_hz, n)
    finally:
        setattr(SlcanParser, "feed_frames", slcan_new)  # noqa: B010
        setattr(yost_imu._StreamParser, "feed", imu_new)  # noqa: B010
        layer.stop()
        services.stop()
    return {"ticks": n, "rate_hz": config.scheduler.rate_hz,
            "decoders_us": {key: _pcts(values) for key, values in sorted(times.items())},
            "read_write_us": with_receive["read_write_us"],
            "read_write_us_without_receive": without_receive["read_write_us"],
            "write_us_without_receive": without_receive["write_us"]}


def run(rig: Rig, duration_s: float = DURATION_S, rate_hz: float = RATE_HZ) -> dict[str, Any]:
    devices, sends = rig.devices, rig.sends
    for label in sends:  # latency pairs count from here: drop set-up traffic
        sends[label].clear()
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
    n_ticks = int(duration_s * rate_hz)
    read_us = {label: np.zeros(n_ticks) for label in devices}
    write_us = {label: np.zeros(n_ticks) for label in devices}
    last_baseline: float | None = None
    period = 1.0 / rate_hz
    t0 = time.perf_counter()
    for k in range(n_ticks):
        deadline = t0 + k * period
        while time.perf_counter() < deadline:
            time.sleep(0.0002)
        snapshot: dict[str, Any] = {}
        for label, device in devices.items():
            a = time.perf_counter()
            device.poll(a)
            snapshot[label] = getattr(device, "latest")()  # noqa: B009 - every kind has latest()
            read_us[label][k] = (time.perf_counter() - a) * 1e6
        now = time.perf_counter()
        for label, frame in snapshot.items():
            if frame is None or frame.meta.seq == last_seq[label]:
                continue
            if label.startswith("insole"):
                sent = rig.insole_sent_at.get(frame.meta.seq)
                if sent is not None:
                    latency[label].append(now - sent)
            elif label.startswith("imu"):
                # bytes in flight break the k-th send <-> seq k pairing on a stream; the
                # device stamp mapped onto this clock is the send time up to the minimum transit
                latency[label].append(now - frame.meta.t_sample_s)
            else:
                index = frame.meta.seq - seq0[label] - 1
                if 0 <= index < len(sends[label]):
                    latency[label].append(now - sends[label][index])
            last_seq[label] = frame.meta.seq
        for label, device in devices.items():
            if isinstance(device, ElmoDrive):
                b = time.perf_counter()
                device.command_torque(0.0, b)
                write_us[label][k] = (time.perf_counter() - b) * 1e6
        stamp = baseline_box[0]
        if stamp is not None and stamp != last_baseline:
            baseline_times.append(time.perf_counter() - stamp)
            last_baseline = stamp
    stop.set()
    io = sum(read_us[label] + write_us[label] for label in EMULATED_SET)
    return {
        "baseline_mailbox": _pcts(baseline_times),
        "transports": {label: _pcts(values) for label, values in latency.items()},
        "write_us": {label: _pcts(write_us[label], 1.0) for label in devices
                     if isinstance(devices[label], ElmoDrive)},
        "read_write_us_emulated_set": {"devices": list(EMULATED_SET),
                                       "p50": round(float(np.percentile(io, 50)), 1),
                                       "p99": round(float(np.percentile(io, 99)), 1)},
        "read_write_share_of_tick": {"p50": round(float(np.percentile(io, 50)) * 1e-6 * rate_hz, 4),
                                     "p99": round(float(np.percentile(io, 99)) * 1e-6 * rate_hz, 4)},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--priority", type=int, default=None, help="SCHED_FIFO priority for the bench")
    parser.add_argument("--quick", action="store_true", help="short runs (<= 15 s in all)")
    parser.add_argument("--rate", type=float, default=None,
                        help="tick rate of both parts (default: 166 Hz for the transports, the config's "
                             "for the emulated mode)")
    parser.add_argument("--trial-s", type=float, default=None,
                        help="seconds of the emulated-mode run (default 6, quick 2; 0 = skip)")
    parser.add_argument("--spin", action="store_true",
                        help="emulated mode: then the same ticks again busy-waiting the whole period "
                             "(caches kept, as on an isolated CPU); burns a CPU for --trial-s")
    parser.add_argument("--decode-ab", action="store_true",
                        help="only the in-place A/B of the decoders in the emulated mode (decode_ab)")
    args = parser.parse_args()
    duration_s = 1.5 if args.quick else DURATION_S
    trial_s = args.trial_s if args.trial_s is not None else (2.0 if args.quick else DURATION_S)
    scheduling = "default"
    if args.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
            scheduling = f"SCHED_FIFO {args.priority}"
        except OSError as exc:
            scheduling = f"SCHED_FIFO refused: {exc}"
    if args.decode_ab:
        print(json.dumps({"bench": "hal_latency.decode_ab", "scheduling": scheduling,
                          "load_average_1min": round(os.getloadavg()[0], 2),
                          **decode_ab(trial_s, args.rate)}))
        return
    rig = Rig()
    rig.build()
    try:
        result = run(rig, duration_s, args.rate or RATE_HZ)
    finally:
        health = rig.stop()
    emulated = emulated_mode(trial_s, args.rate, args.spin) if trial_s > 0 else None
    print(json.dumps({
        "bench": "hal_latency", "quick": args.quick, "rate_hz": args.rate or RATE_HZ, "duration_s": duration_s,
        "scheduling": scheduling, "load_average_1min": round(os.getloadavg()[0], 2), **result,
        "health_at_end": health, "emulated_mode": emulated,
        "note": "CAN feedback is answered on the SYNC sent after the write and the load cell on the "
                "request sent in poll, so both reach the next tick's snapshot: about one period. "
                "can_slcan_pty_pythoncan is python-can's slcan interface (the old emulated path).",
    }))


if __name__ == "__main__":
    main()
