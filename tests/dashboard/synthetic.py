"""A small synthetic control loop for dashboard tests: real ``TelemetryWriter``
rings and a real ``MailboxServer``, gait-like signals, and command answers in
the event ring the way ``framework/loop.py`` gives them (``<id> <cmd>[: why]``).

Deterministic: every value is a function of the tick index. ``wall_ns`` (the
stamp the dashboard derives rates from) is the real clock by default; a test that
asserts on rates passes ``wall_ns=lambda seq: ...`` and steps the loop with
``run_ticks``, so the rates are exact whatever the machine's load.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from framework.telemetry import MailboxServer, TelemetryWriter, empty_tick
from framework.telemetry.commands import command_args, command_name

JOINTS = ("knee", "ankle")
STRIDE_S = 1.0
STANCE_FRACTION = 0.6


class SyntheticLoop:
    def __init__(self, name: str, rate_hz: float = 500.0,
                 controllers: dict[str, list[str]] | None = None, capacity: int = 8192,
                 wall_ns: Callable[[int], int] | None = None) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self._wall_ns = wall_ns
        self.controllers = controllers or {"knee": ["joint_pd", "zero_torque", "joint_pd"],
                                           "ankle": ["joint_pd", "zero_torque"]}
        self.active = {slot: 0 for slot in self.controllers}
        self.params: dict[str, dict[str, Any]] = {slot: {} for slot in self.controllers}
        self.estop = False
        self.trial_active = False
        self.layout = insole_layout(InsoleGeometry())
        metadata = {"slots": ["ankle", "knee"], "controllers": self.controllers,
                    "joints": list(JOINTS), "devices": ["knee", "ankle", "insole"],
                    "rate_hz": rate_hz, "mode": "synthetic", "telemetry": name}
        self.writer = TelemetryWriter(name, capacity, metadata)
        self.mailbox = MailboxServer(name)
        self.rec = empty_tick()
        self.seq = 0
        self.commands_seen: list[tuple[str, str, dict[str, Any]]] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- the per-tick work -------------------------------------------------
    def tick(self) -> None:
        t = self.seq / self.rate_hz
        self._commands(t)
        self._fill(t)
        self.rec["wall_ns"] = self.wall_now()
        self.writer.ticks.publish(self.rec)
        self.seq += 1

    def _fill(self, t: float) -> None:
        rec = self.rec
        phase = (t % STRIDE_S) / STRIDE_S
        stance = phase < STANCE_FRACTION
        knee = 0.6 * max(0.0, math.sin(2 * math.pi * (phase - 0.55))) + 0.05
        ankle = 0.15 * math.sin(2 * math.pi * phase)
        rec["seq"] = self.seq
        rec["t_s"] = t
        rec["q"] = (t * 1.1, 0.85, 0.1 * math.sin(2 * math.pi * phase), knee, ankle)
        rec["domain"] = 0 if stance else 1
        rec["phase"] = phase
        rec["in_contact"] = int(stance)
        rec["joint_pos_rad"] = (knee, ankle)
        rec["desired_rad"] = (knee + 0.02, ankle - 0.01)
        ctrl = np.array([30.0 * math.sin(2 * math.pi * phase), -60.0 * max(0.0, math.sin(math.pi * phase))])
        rec["torque_ctrl_nm"] = ctrl
        rec["torque_cmd_nm"] = np.zeros(2) if self.estop else ctrl
        rec["clf_v"] = 0.5 + 0.4 * math.sin(2 * math.pi * phase)
        rec["clf_vdot"] = -0.8 * math.cos(2 * math.pi * phase)
        rec["clf_bound"] = -10.0 * float(rec["clf_v"])
        rec["delta"] = 0.0 if phase < 0.8 else 0.3
        rec["qp_status"] = 1
        rec["solve_us"] = 40.0 + 5.0 * math.sin(2 * math.pi * phase)
        rec["active_controller"] = (self.active["knee"], self.active["ankle"])
        self._insole(phase / STANCE_FRACTION if stance else None)
        rec["device_health"][:3] = 0
        rec["device_age_ms"][:3] = (0.5, 0.5, 3.0)
        rec["sensor_seq"] = (self.seq, -1, self.seq // 5, -1)
        rec["estop"] = int(self.estop)
        rec["trial_active"] = int(self.trial_active)
        rec["lateness_us"] = 5.0 + (self.seq % 7)

    def _insole(self, stance_frac: float | None) -> None:
        rec = self.rec
        if stance_frac is None:
            rec["insole_cells_kpa"] = 0.0
            rec["insole_fz_n"] = 0.0
            rec["insole_cop_m"] = np.nan
            return
        x = self.layout.x_m
        centre = -0.04 + 0.2 * stance_frac  # the load rolls from heel to toe
        cells = 150.0 * np.exp(-((x - centre) / 0.03) ** 2) * math.sin(math.pi * max(stance_frac, 0.05))
        rec["insole_cells_kpa"] = cells
        fz = float(cells.sum() * self.layout.cell_area_m2 * 1e3)
        rec["insole_fz_n"] = fz
        weights = cells / cells.sum() if cells.sum() > 0 else np.zeros_like(cells)
        rec["insole_cop_m"] = (float(weights @ x), float(weights @ self.layout.y_m))
        rec["est_ground"] = (0.0, fz, fz * float(rec["insole_cop_m"][0]))

    def _commands(self, t: float) -> None:
        for cmd in self.mailbox.poll():
            name, args = command_name(cmd), command_args(cmd)
            self.commands_seen.append((name, cmd.who, dict(args)))
            error = self._apply(name, args)
            kind = "command_rejected" if error else "command_applied"
            self.event(t, kind, f"{cmd.id} {name}{': ' + error if error else ''}",
                       f"operator:{cmd.who}"[:32], ref=cmd.id)

    def _apply(self, cmd: str, args: dict[str, Any]) -> str | None:
        if cmd == "estop":
            self.estop = True
        elif cmd == "reset":
            if not self.estop:
                return "not e-stopped"
            self.estop = False
        elif cmd == "swap":
            names = self.controllers.get(str(args.get("slot")))
            if names is None or args.get("type") not in names:
                return f"'{args.get('type')}' is not configured"
            self.active[str(args["slot"])] = names.index(str(args["type"]))
        elif cmd == "set_params":
            self.params[str(args.get("slot"))].update(args.get("params") or {})
        elif cmd == "trial_start":
            if self.trial_active:
                return "trial already running"
            self.trial_active = True
        elif cmd == "trial_stop":
            if not self.trial_active:
                return "no trial running"
            self.trial_active = False
        elif cmd == "trial_meta":
            self.event(self.seq / self.rate_hz, "trial_meta", json.dumps(args)[:192], "operator")
        return None

    def wall_now(self) -> int:
        """The wall clock of the current tick: injected, or ``time.time_ns()``."""
        return self._wall_ns(self.seq) if self._wall_ns is not None else time.time_ns()

    def event(self, t: float, kind: str, detail: str, source: str, ref: str = "") -> None:
        self.writer.event(t, self.seq, kind, source, detail, self.wall_now(), ref)

    # -- running -----------------------------------------------------------
    def run_ticks(self, n: int) -> None:
        for _ in range(n):
            self.tick()

    def start(self) -> SyntheticLoop:
        self._thread = threading.Thread(target=self._run, daemon=True, name="synthetic-loop")
        self._thread.start()
        return self

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            self.tick()
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                next_t = time.perf_counter()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.writer.close()
        self.mailbox.close()

    def __enter__(self) -> SyntheticLoop:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
