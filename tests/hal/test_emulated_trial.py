"""A short emulated trial with the fault plan of configs/emulated_faults.yaml: the
real loop, drivers, transports (SLCAN and Yost over TCP on 127.0.0.1, INSL over UDP)
and the emulator process, in real time. Asserts the fault events, the safety
layer's response (numbers, not just presence) and the loss accounting against
the plan. Nothing here is a wall-clock rate, latency or count over a real-time
window (a loaded machine changes those, not the behaviour): the numbers are in
``bench/hal_latency.py --trial``.

The tick observer below only records what the real HAL returned and what the
real safety layer decided; it changes nothing.
"""

from __future__ import annotations

import collections
import gc
import itertools
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.safety import InputStatus
from framework.signals import SensorFrame
from hal.emulators.process import EmulatorProcess

ROOT = Path(__file__).resolve().parents[2]
DURATION_S = 10.0  # the plan kills the IMU stream at 8.0 s (plan clock) for 0.2 s
KILL_S = 0.2


@dataclass
class TickNote:
    t: float
    imu_seq: int
    imu_t_sample: float
    imu_t_receive: float
    stale: frozenset[str]


#: Threads of the loop's process started by the run and alive at tick 300 (~1.8 s in).
THREADS_AT_TICK: list[str] = []


@pytest.fixture(scope="module")
def trial() -> Iterator[tuple[dict[str, Any], list[TickNote], ControlLoop]]:
    before = {t.ident for t in threading.enumerate()}
    config = load_config(ROOT / "configs/emulated_faults.yaml", [
        f"duration_s={DURATION_S}", "telemetry.name=test_emulated_faults",
        # walking is judged elsewhere; a fall must not end this timing trial early
        "sim.end_on_fall=false"])
    loop = ControlLoop.from_config(config)
    notes: list[TickNote] = []
    frames: list[SensorFrame] = []
    read, check = loop.hal.read, loop.safety.check_inputs

    def observed_read(now_s: float) -> SensorFrame:
        frame = read(now_s)
        frames.append(frame)
        if len(frames) == 300:
            THREADS_AT_TICK.extend(t.name for t in threading.enumerate() if t.ident not in before)
        return frame

    def observed_check(frame: SensorFrame) -> InputStatus:
        status = check(frame)
        imu = frame.imu
        notes.append(TickNote(frame.t_s, imu.meta.seq if imu else -1,
                              imu.meta.t_sample_s if imu else float("nan"),
                              imu.meta.t_receive_s if imu else float("nan"), status.stale))
        return status

    loop.hal.read = observed_read  # type: ignore[method-assign]
    loop.safety.check_inputs = observed_check  # type: ignore[method-assign]
    try:
        summary = loop.run()
    finally:
        loop.close()
        # the loop made this (pytest's) thread SCHED_FIFO: hand it back
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        gc.unfreeze()
    yield summary, notes, loop


def _events(summary: dict[str, Any], kind: str, text: str = "") -> list[dict[str, Any]]:
    return [e for e in summary["safety_events"] if e["kind"] == kind and text in e["detail"]]


@pytest.mark.slow
def test_trial_runs_in_real_time_through_the_faults(
        trial: tuple[dict[str, Any], list[TickNote], ControlLoop]) -> None:
    summary, _notes, loop = trial
    assert summary["hal_mode"] == "emulated"
    assert summary["stop_reason"] == "duration reached"
    assert summary["realtime"]["not_applied"] == []
    devices = {d["name"]: d for d in summary["devices"]}
    assert set(devices) == {"knee", "ankle", "load_cell", "insole", "imu"}
    for name in ("knee", "ankle", "load_cell"):  # one sample per SYNC / poll, not a fault at the end
        d = devices[name]
        assert d["received"] > 0 and d["health"] != "fault", f"{name}: {d['health']}: {d['reason']}"
    assert devices["imu"]["received"] > summary["ticks"]  # the IMU streams faster than the loop
    # per-device latency from the HAL's log, also reported as device_latency events
    latency = loop.hal.latency_report()
    assert set(latency) == set(devices)
    assert all(r["n"] > 0 and 0.0 <= r["p50_ms"] <= r["p99_ms"] <= r["max_ms"] for r in latency.values())
    assert _events(summary, "device_latency", "imu p50")


@pytest.mark.slow
def test_the_loop_process_receives_without_device_threads(
        trial: tuple[dict[str, Any], list[TickNote], ControlLoop]) -> None:
    summary, _notes, _loop = trial
    assert summary["ticks"] > 300
    # drives' and load cell's CAN notifiers, IMU and insole receivers, the emulator pipe:
    # all received in the loop's own thread (poll / step) while it ran
    assert THREADS_AT_TICK == []


@pytest.mark.slow
def test_insole_loss_is_counted_within_tolerance_of_the_plan(
        trial: tuple[dict[str, Any], list[TickNote], ControlLoop]) -> None:
    summary, _notes, loop = trial
    insole = next(d for d in summary["devices"] if d["name"] == "insole")
    world = loop.services.get("emulators")
    assert isinstance(world, EmulatorProcess)
    injected = world.injected["insole"]["loss"]
    sent = world.emulator_stats["insole"]["sent"]  # frames that left the sender
    planned = injected / (sent + injected)
    assert 0.03 < planned < 0.07  # 5 % of ~2000 frames: 2 points is over 4 sigma
    # the driver counts sequence gaps, up to its last read; the sender runs on for the
    # shutdown (~0.5 s), so the plan may have dropped a few more
    assert injected - 8 <= insole["lost"] <= injected
    fraction = insole["lost"] / (insole["received"] + insole["lost"])
    assert fraction == pytest.approx(planned, abs=0.005)
    # a lost frame makes the insole stale for a tick: the safety layer falls back and clears
    stale = _events(summary, "stale_input", "insole")
    assert len(stale) >= 5
    assert len(_events(summary, "fallback", "insole")) >= len(stale) - 1


@pytest.mark.slow
def test_imu_kill_is_detected_within_one_tick_and_recovers(
        trial: tuple[dict[str, Any], list[TickNote], ControlLoop]) -> None:
    summary, notes, loop = trial
    dt = 1.0 / 166
    stale_after = loop.config.hal.stale_after_s["imu"]
    # the kill as the loop saw it: the longest gap between new IMU samples
    fresh = [(a, b) for a, b in itertools.pairwise(notes) if b.imu_seq != a.imu_seq]
    # (the last tick still showing the sample before the kill, the first with a new one)
    held, first_back = max(fresh, key=lambda pair: pair[1].imu_t_sample - pair[0].imu_t_sample)
    t_last = held.imu_t_sample
    gap = first_back.imu_t_sample - t_last
    # no sample during the kill window (one IMU period of slack at its edge); the upper
    # bound only rules out a stream that never came back properly
    assert KILL_S - 0.01 < gap < KILL_S + 0.5
    # stale within one tick of the limit: the first tick with the last sample too old. The
    # window starts at the first tick that holds that sample: on a loaded machine a tick
    # between its sample time and its arrival may still show an older sample, rightly stale
    # (seen in CI: stale 0.7 ms after the last sample's time), which is not the kill
    first_held = next(n for n in notes if n.imu_seq == held.imu_seq)
    window = [n for n in notes if first_held.t <= n.t < first_back.t]
    stale_ticks = [n for n in window if "imu" in n.stale]
    assert stale_ticks, "the safety layer never saw the IMU as stale"
    t_detect = stale_ticks[0].t
    assert 0.0 < t_detect - (t_last + stale_after) <= dt + 1e-6
    assert all("imu" not in n.stale for n in window if n.t - t_last < stale_after)
    # and stale on every tick until a new sample arrived, never after
    during = [n for n in notes if t_detect <= n.t < first_back.t]
    assert all("imu" in n.stale for n in during)
    after = [n for n in notes if n.t >= first_back.t]
    assert after and "imu" not in after[0].stale
    # the record: fault window, the safety layer's fallback in the detection tick, clearing
    start = _events(summary, "fault_start", "imu: disconnect")
    end = _events(summary, "fault_end", "imu: disconnect recovered")
    kinds = collections.Counter(e["kind"] for e in summary["safety_events"])
    assert len(start) == 1 and len(end) == 1, (  # say what crowded them out, if anything did
        f"fault events {len(start)}/{len(end)}; summary events dropped "
        f"{summary['events_dropped']}; kinds {dict(kinds)}")
    assert 0.0 <= start[0]["t"] - t_last < 0.5  # relayed after the last sample, not long after
    assert KILL_S - 0.03 < end[0]["t"] - start[0]["t"] < KILL_S + 0.5
    fallback = [e for e in _events(summary, "fallback", "imu") if e["t"] == pytest.approx(t_detect)]
    assert fallback, f"no fallback naming the IMU at t={t_detect:.4f}"
    recovered = [e for e in summary["safety_events"]
                 if e["kind"] in ("fallback_cleared", "fallback") and e["t"] >= first_back.t - 1e-5
                 and "imu" not in e["detail"]]
    assert recovered and recovered[0]["t"] - first_back.t < 2 * dt
