"""The manager's plain path (``ControllerManager._update_plain``: no take-over candidate,
``_run_slot`` inlined) decides what the general path decides.

Two managers of the bench stand's config, fed the same seeded ticks; one has ``_takeover``
forced on, which runs the general loop (with no take-over candidate its standby set is empty,
so that loop is the code before the plain path). Controllers are scripted per tick: their
real output, ``ok=False`` with and without a reason, a NaN or a missing torque, an exception,
inputs declared unusable, recovery, fallbacks that hold or fail too, and swaps with a blend ramp in between. Every tick:
torques (bits), outputs, fallback / failed slots, events and the slots' states are equal.
"""

from __future__ import annotations

import dataclasses
import math
import random
import struct
from pathlib import Path
from typing import Any

import numpy as np

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.manager import ControllerManager
from framework.signals import ControllerOutput, Domain, EstimatedState, SensorFrame

ROOT = Path(__file__).resolve().parents[2]
MODES = ["real", "real", "real", "not_ok", "not_ok_no_reason", "nan", "missing", "raise", "unusable"]


def _manager() -> ControllerManager:
    cfg = load_config(ROOT / "configs" / "bench_stand.yaml", ["scheduler.realtime=false"])
    return ControlLoop.from_config(cfg, telemetry=False).manager


def _script(manager: ControllerManager, schedule: dict[str, str]) -> None:
    """Wrap every candidate's and fallback's update so that it does what the schedule says."""
    for slot in manager.slots.values():
        for ctrl, key in [*((c, slot.name) for c in slot.candidates.values()), (slot.fallback, f"{slot.name}:fallback")]:
            if ctrl is None or hasattr(ctrl, "_scripted"):
                continue
            real = ctrl.update

            def update(inputs: Any, real: Any = real, key: str = key) -> ControllerOutput:
                mode = schedule.get(key, "real")
                if mode == "raise":
                    raise RuntimeError(f"scripted failure in {key}")
                out = real(inputs)
                if mode == "not_ok":
                    return dataclasses.replace(out, ok=False, reason="scripted")
                if mode == "not_ok_no_reason":
                    return dataclasses.replace(out, ok=False, reason="")
                if mode == "nan":
                    return dataclasses.replace(out, torque_nm=dict.fromkeys(out.torque_nm, math.nan))
                if mode == "missing":
                    return dataclasses.replace(out, torque_nm={})
                return out

            ctrl.update = update  # type: ignore[method-assign]
            ctrl._scripted = True  # type: ignore[attr-defined]


def _bits(torques: dict[str, float]) -> list[tuple[str, bytes]]:
    return [(k, struct.pack("<d", v)) for k, v in torques.items()]


def _slots(manager: ControllerManager) -> list[tuple[Any, ...]]:
    return [(s.name, s.active_name, s.fallback_active, s.fallback_reason, s.fallback_failed, s.ramp is not None)
            for s in manager.slots.values()]


def test_plain_path_equals_general_path() -> None:
    plain, general = _manager(), _manager()
    assert not plain._takeover
    general._takeover = True  # the general loop; no candidate takes over, so its standby is empty
    schedules: list[dict[str, str]] = [{}, {}]
    _script(plain, schedules[0])
    _script(general, schedules[1])
    rng = random.Random(21)
    state_rng = np.random.default_rng(21)
    seen_modes: set[str] = set()
    fallbacks = failures = swaps = rescued = 0
    for tick in range(3000):
        t = tick * 1e-3
        q, qd = state_rng.normal(size=5), state_rng.normal(size=5)
        state = EstimatedState(t, q, qd, Domain.NON_STANCE, 0.0, np.zeros(3), np.full(3, math.nan), False, True)
        sensors = SensorFrame(t, {}, None, None, None)
        unusable: frozenset[str] = frozenset()
        schedule: dict[str, str] = {}
        if rng.random() < 0.3:  # runs of trouble, then recovery
            for name in plain.order:
                mode = rng.choice(MODES)
                seen_modes.add(mode)
                if mode == "unusable":
                    unusable = frozenset({"joints"})
                else:
                    schedule[name] = mode
                if rng.random() < 0.3:  # the fallback fails too, now and then
                    schedule[f"{name}:fallback"] = rng.choice(MODES[3:-1])
        for s in schedules:
            s.clear()
            s.update(schedule)
        if rng.random() < 0.01:  # a swap between the knee's two controllers, blended by the ramp
            knee = plain.slots["knee"]
            other = next(n for n in knee.names if n != knee.active_name)
            assert plain.request_swap("knee", other, "test") is None
            assert general.request_swap("knee", other, "test") is None
            swaps += 1
        plain.apply_pending(t, state)
        general.apply_pending(t, state)
        a = plain.update_from(t, 1e-3, state, sensors, {}, unusable)
        b = general.update_from(t, 1e-3, state, sensors, {}, unusable)
        assert _bits(a.torques) == _bits(b.torques), tick
        assert repr(a.outputs) == repr(b.outputs), tick
        assert (a.fallback_slots, a.failed_slots) == (b.fallback_slots, b.failed_slots), tick
        assert _slots(plain) == _slots(general), tick
        assert plain.drain_events() == general.drain_events(), tick
        fallbacks += bool(a.fallback_slots)
        failures += bool(a.failed_slots)
        rescued += any(a.outputs[n].ok for n in a.fallback_slots)  # a fallback that held
    assert seen_modes == set(MODES)
    assert fallbacks > 300 and failures > 300 and rescued > 100 and swaps >= 10
