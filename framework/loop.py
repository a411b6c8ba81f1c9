"""The control loop: one tick is read -> estimate -> control -> safety ->
write -> publish, readable in :meth:`ControlLoop.tick`.

Nothing else runs in this process: the dashboard and the recorder read the
telemetry ring from their own processes and talk back through the mailbox.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from framework.config.models import RunConfig
from framework.controller import ControlInputs
from framework.manager import ControllerManager
from framework.registry import Registry, default_registry
from framework.safety import SafetyEvent, SafetyFlag, SafetyLayer
from framework.scheduler import (
    Scheduler,
    StopLoop,
    TimingStats,
    apply_realtime_settings,
    restore_realtime_state,
    save_realtime_state,
)
from framework.signals import (
    Domain,
    EstimatedState,
    Health,
    JointCommand,
    QpStatus,
    SampleMeta,
    SensorFrame,
)
from framework.telemetry import STAGES, MailboxServer, TelemetryWriter, empty_tick
from framework.telemetry.mailbox import Command
from framework.telemetry.record import INPUTS, MAX_DEVICES
from framework.trial.scoring import MIN_DOMAIN_S, score_arrays
from hal.interfaces import HardwareLayer

log = logging.getLogger(__name__)

JOINTS = ("knee", "ankle")
MAX_SUMMARY_EVENTS = 2000


class Estimator(Protocol):
    def update(self, frame: SensorFrame) -> EstimatedState: ...


class JointOnlyEstimator:
    """For runs without a gait (bench stand): joints only, socket fixed."""

    def update(self, frame: SensorFrame) -> EstimatedState:
        q = np.zeros(5)
        qd = np.zeros(5)
        for offset, joint in enumerate(JOINTS):
            state = frame.joints.get(joint)
            if state is not None:
                q[3 + offset] = state.position_rad
                qd[3 + offset] = state.velocity_rad_s
        return EstimatedState(frame.t_s, q, qd, Domain.NON_STANCE, 0.0, np.zeros(3),
                              np.full(3, math.nan), False, valid=bool(frame.joints))


def build_estimator(config: RunConfig) -> Estimator:
    if config.gait is None:
        return JointOnlyEstimator()
    from framework.estimation import Estimator as GaitEstimator

    estimator: Estimator = GaitEstimator(config.device, config.gait, config.scheduler.rate_hz, config.estimation)
    return estimator


class HalBuildError(Exception):
    pass


def build_hal(config: RunConfig) -> HardwareLayer:
    """The device set for ``hal.mode``; imports only the mode's own modules."""
    mode = config.hal.mode
    try:
        if mode == "standin":
            from hal.standin import build_standin_hal

            return build_standin_hal(config.device)
        if mode == "sim":
            from hal.sim import build_sim_hal

            return build_sim_hal(config)
        from hal.build import build_emulated_hal, build_hardware_hal

        return build_emulated_hal(config) if mode == "emulated" else build_hardware_hal(config)
    except ImportError as exc:
        raise HalBuildError(f"hal.mode '{mode}' is not available: {exc}") from exc


@dataclass
class WalkingStats:
    """Prosthesis strides (foot strikes, with domain blips shorter than ``MIN_DOMAIN_S``
    merged, as the trial scoring does) counted online, and the knee tracking history.

    ``steps`` in the summary counts both legs, as cadence does (two steps per stride): the
    prosthesis' own foot strikes and the other foot's, which precede each prosthesis lift-off.
    """

    capacity: int
    steps: int = 0
    falls: int = 0
    count: int = 0
    _domain: int = -1
    _since_s: float = 0.0
    _confirmed: int = -1
    t: np.ndarray = field(init=False)
    domain: np.ndarray = field(init=False)
    knee: np.ndarray = field(init=False)
    desired: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.t = np.zeros(self.capacity)
        self.domain = np.zeros(self.capacity, dtype=np.uint8)
        self.knee = np.zeros(self.capacity)
        self.desired = np.zeros(self.capacity)

    def update(self, t: float, domain: int, knee: float, desired: float) -> None:
        if domain != self._domain:
            self._domain, self._since_s = domain, t
        if domain != self._confirmed and t - self._since_s >= MIN_DOMAIN_S - 1e-9:
            if self._confirmed >= 0:
                self.steps += 1  # stance start: this foot's strike; lift-off: the other foot struck
            self._confirmed = domain
        i = self.count % self.capacity
        self.t[i], self.domain[i], self.knee[i], self.desired[i] = t, domain, knee, desired
        self.count += 1

    def _ordered(self, values: np.ndarray) -> np.ndarray:
        if self.count <= self.capacity:
            return values[: self.count]
        split = self.count % self.capacity
        return np.concatenate([values[split:], values[:split]])

    def summary(self) -> dict[str, Any]:
        score = score_arrays(self._ordered(self.t), self._ordered(self.domain), self._ordered(self.knee),
                             self._ordered(self.desired), n_cycles=1 << 30)

        def finite(value: float) -> float | None:
            return value if math.isfinite(value) else None

        return {"steps": self.steps, "strides": self.steps // 2, "falls": self.falls,
                "knee_rmse_rad": {"stance": finite(score.stance_rmse_rad), "swing": finite(score.swing_rmse_rad)},
                "cycles_scored": score.cycles_scored, "warmup_cycles": score.warmup_cycles}


class ControlLoop:
    """Owns one run's per-tick flow. Build with :meth:`from_config`."""

    def __init__(self, config: RunConfig, hal: HardwareLayer, estimator: Estimator,
                 manager: ControllerManager, telemetry: TelemetryWriter | None,
                 mailbox: MailboxServer | None) -> None:
        self.config = config
        self.hal = hal
        self.estimator = estimator
        self.manager = manager
        self.telemetry = telemetry
        self.mailbox = mailbox
        self.rate_hz = config.scheduler.rate_hz
        self.dt = 1.0 / self.rate_hz
        self.joint_names = tuple(j for j in JOINTS if j in hal.joints)
        present = frozenset(["joints"] + [name for name, dev in (("load_cell", hal.load_cell), ("insole", hal.insole),
                                                                  ("imu", hal.imu)) if dev is not None])
        self.safety = SafetyLayer(config.safety, config.hal, config.device, self.joint_names, self.rate_hz, present)
        self.scheduler = Scheduler(self.rate_hz, config.paced_realtime, config.scheduler.spin_us,
                                   config.scheduler.overrun_policy, config.scheduler.max_consecutive_overruns,
                                   n_stages=len(STAGES))
        self.stats: TimingStats = self.scheduler.stats
        self.rec = empty_tick()
        self.world_us = np.zeros(self.stats.capacity)
        self.events: list[dict[str, Any]] = []
        self.events_dropped = 0
        self.walking = WalkingStats(self.stats.capacity)
        self.trial_active = False
        self.stop_reason = ""
        self.seq = 0
        self.t = 0.0
        self._activated = False
        self._stop_requested = False
        self._last_publish_us = 0.0
        self._slot_names = {slot: names for slot, names in manager.controller_names().items()}
        self._last_devices: tuple[Any, ...] = ()

    @classmethod
    def from_config(cls, config: RunConfig, registry: Registry | None = None,
                    telemetry: bool = True) -> ControlLoop:
        registry = registry or default_registry()
        manager = ControllerManager(config, registry)
        hal = build_hal(config)
        estimator = build_estimator(config)
        writer = mailbox = None
        if telemetry:
            writer = TelemetryWriter(config.telemetry.name, config.telemetry.capacity, {})
            mailbox = MailboxServer(config.telemetry.name)
        loop = cls(config, hal, estimator, manager, writer, mailbox)
        if writer is not None:
            writer.ticks.set_metadata(loop.metadata())
        return loop

    def metadata(self) -> dict[str, Any]:
        devices = [d.name for d in self.hal.devices()][:MAX_DEVICES]
        return {
            "slots": list(self.manager.order), "controllers": self._slot_names,
            "joints": list(self.joint_names), "devices": devices, "rate_hz": self.rate_hz,
            "mode": self.config.hal.mode, "config_file": self.config.source_file,
            "stages": list(STAGES), "inputs": list(INPUTS), "pid": os.getpid(),
            "started_wall_ns": time.time_ns(), "telemetry": self.config.telemetry.name,
        }

    # ------------------------------------------------------------------
    def tick(self, index: int, t: float, lateness_us: float) -> bool:
        clock = time.perf_counter
        stats_index = self.stats.record(lateness_us)
        self.t = t
        t0 = clock()
        self._handle_commands(t)
        frame = self.hal.read(t)
        self._last_devices = frame.devices
        t1 = clock()
        state = self.estimator.update(frame)
        t2 = clock()
        inputs_status = self.safety.check_inputs(frame)
        if not self._activated:
            self.manager.activate(state)
            self._activated = True
        self.manager.apply_pending(t, state)
        decision = self.manager.update(ControlInputs(t, self.dt, state, frame, {}), inputs_status.unusable)
        t3 = clock()
        extra = SafetyFlag.NONE
        if decision.fallback_slots:
            extra |= SafetyFlag.FALLBACK
        if decision.failed_slots:
            extra |= SafetyFlag.CONTROLLER_FAILED
        torques, enabled, flags = self.safety.apply(t, decision.torques, frame, inputs_status, extra)
        t4 = clock()
        self.hal.write(JointCommand(t, torques, enabled))
        t5 = clock()
        self.hal.advance(t + self.dt)  # the simulated world (lockstep); timed apart from the loop's stages
        t_world = clock()
        keep = self._collect_world_events(t)
        self._fill_record(t, frame, state, decision, torques, flags, lateness_us)
        if self.telemetry is not None:
            self.telemetry.ticks.publish(self.rec)
        self._publish_events(t)
        t6 = clock()
        self.stats.stages_us[stats_index] = (
            (t1 - t0) * 1e6, (t2 - t1) * 1e6, (t3 - t2) * 1e6, (t4 - t3) * 1e6, (t5 - t4) * 1e6,
            (t6 - t_world) * 1e6)
        self.world_us[stats_index % self.world_us.shape[0]] = (t_world - t5) * 1e6
        self._last_publish_us = (t6 - t_world) * 1e6
        self.seq += 1
        if self.config.duration_s is not None and t + self.dt >= self.config.duration_s - 1e-9:
            self.stop_reason = self.stop_reason or "duration reached"
            return False
        return keep and not self._stop_requested

    # ------------------------------------------------------------------
    def _handle_commands(self, t: float) -> None:
        if self.mailbox is None:
            return
        for command in self.mailbox.poll():
            error = self._apply_command(t, command)
            kind = "command_rejected" if error else "command_applied"
            self._event(t, kind, f"{command.id} {command.cmd}{': ' + error if error else ''}", command.who)
        for _raw, why in self.mailbox.rejected:
            self._event(t, "command_rejected", f"malformed: {why}", "mailbox")
        self.mailbox.rejected.clear()

    def _apply_command(self, t: float, command: Command) -> str | None:
        args = command.args
        who = f"operator:{command.who}"[:32]
        if command.cmd == "estop":
            self.safety.estop(t, str(args.get("reason", "e-stop requested")), who)
        elif command.cmd == "reset":
            if not self.safety.reset(t, who):
                return "not e-stopped"
        elif command.cmd == "swap":
            return self.manager.request_swap(str(args.get("slot", "")), str(args.get("type", "")), who)
        elif command.cmd == "set_params":
            params = args.get("params")
            if not isinstance(params, dict):
                return "params must be an object"
            return self.manager.request_params(str(args.get("slot", "")), params, who)
        elif command.cmd == "mark":
            self._event(t, "mark", str(args.get("note", ""))[:192], who)
        elif command.cmd == "trial_start":
            if self.trial_active:
                return "trial already running"
            self.trial_active = True
            self._event(t, "trial_start", str(args.get("note", ""))[:192], who)
        elif command.cmd == "trial_stop":
            if not self.trial_active:
                return "no trial running"
            self.trial_active = False
            self._event(t, "trial_stop", str(args.get("note", ""))[:192], who)
        elif command.cmd == "trial_meta":
            self._event(t, "trial_meta", json.dumps(args, separators=(",", ":"))[:192], who)
        elif command.cmd == "stop":
            self._stop_requested = True
            self.stop_reason = f"stop requested by {command.who}"
        return None

    def _collect_world_events(self, t: float) -> bool:
        keep = True
        for kind, detail in self.hal.world_events():
            if kind == "fall":
                self.walking.falls += 1
                self._event(t, "fall", detail, "sim")
                self.stop_reason = f"fall: {detail}"
                keep = False
            elif kind not in ("foot_strike", "lift_off"):
                self._event(t, kind, detail, "sim")
        return keep

    def _event(self, t: float, kind: str, detail: str, source: str) -> None:
        if len(self.events) < MAX_SUMMARY_EVENTS:
            self.events.append({"t": round(t, 6), "kind": kind, "detail": detail, "source": source})
        else:
            self.events_dropped += 1
        if self.telemetry is not None:
            self.telemetry.event(t, self.seq, kind, source, detail, time.time_ns())

    def _publish_events(self, t: float) -> None:
        pending: list[SafetyEvent] = self.safety.drain_events() + self.manager.drain_events()
        for ev in pending:
            self._event(t if math.isnan(ev.t) else ev.t, ev.kind, ev.detail, ev.source)

    def _fill_record(self, t: float, frame: SensorFrame, state: EstimatedState, decision: Any,
                     torques: dict[str, float], flags: SafetyFlag, lateness_us: float) -> None:
        rec = self.rec
        rec["seq"] = self.seq
        rec["t_s"] = t
        rec["wall_ns"] = time.time_ns()
        rec["q"] = state.q
        rec["qd"] = state.qd
        rec["domain"] = int(state.domain)
        rec["phase"] = state.phase
        rec["in_contact"] = state.in_contact
        rec["est_ground"] = state.ground
        rec["socket_wrench"] = state.socket_wrench
        desired = [math.nan, math.nan]
        desired_vel = [math.nan, math.nan]
        ctrl = [0.0, 0.0]
        for i, joint in enumerate(JOINTS):
            js = frame.joints.get(joint)
            if js is not None:
                rec["joint_pos_rad"][i] = js.position_rad
                rec["joint_vel_rad_s"][i] = js.velocity_rad_s
                rec["joint_torque_meas_nm"][i] = js.torque_nm
            ctrl[i] = decision.torques.get(joint, 0.0)
        knee_output = None
        for slot_name, output in decision.outputs.items():
            for i, joint in enumerate(JOINTS):
                if joint in output.desired_rad:
                    desired[i] = output.desired_rad[joint]
                    desired_vel[i] = output.desired_vel_rad_s.get(joint, math.nan)
            if "knee" in output.torque_nm:
                knee_output = output
            runtime = self.manager.slots[slot_name]
            index = JOINTS.index(slot_name) if slot_name in JOINTS else None
            if index is not None:
                rec["active_controller"][index] = runtime.names.index(runtime.active_name)
                rec["fallback_active"][index] = runtime.fallback_active
        rec["desired_rad"] = desired
        rec["desired_vel_rad_s"] = desired_vel
        rec["torque_ctrl_nm"] = ctrl
        rec["torque_cmd_nm"] = [torques.get(j, 0.0) for j in JOINTS]
        if knee_output is not None:
            rec["clf_v"] = knee_output.clf_v
            rec["clf_vdot"] = knee_output.clf_vdot
            rec["clf_bound"] = knee_output.clf_bound
            rec["delta"] = knee_output.delta
            rec["qp_status"] = int(knee_output.qp_status)
            rec["qp_iterations"] = knee_output.qp_iterations
            rec["solve_us"] = knee_output.solve_time_s * 1e6
        else:
            rec["qp_status"] = int(QpStatus.NOT_APPLICABLE)
        self._fill_sensors(frame)
        for i, health in enumerate(frame.devices[:MAX_DEVICES]):
            rec["device_health"][i] = int(health.health)
            rec["device_age_ms"][i] = health.age_s * 1e3
            rec["device_lost"][i] = health.lost
        rec["lateness_us"] = lateness_us
        rec["overruns"] = self.stats.overruns
        rec["safety_flags"] = int(flags)
        rec["estop"] = self.safety.estopped
        rec["trial_active"] = self.trial_active
        rec["stage_us"][-1] = self._last_publish_us
        self.walking.update(t, int(state.domain), float(rec["joint_pos_rad"][0]), desired[0])
        rec["steps"] = self.walking.steps
        truth = self.hal.truth()
        if truth:
            rec["true_q"] = truth.get("q", math.nan)
            rec["true_qd"] = truth.get("qd", math.nan)
            rec["true_ground"] = truth.get("ground", math.nan)
            rec["true_socket_wrench"] = truth.get("socket_wrench", math.nan)
            rec["true_cop_x_m"] = truth.get("cop_x_m", math.nan)

    def _fill_sensors(self, frame: SensorFrame) -> None:
        rec = self.rec
        metas: list[SampleMeta | None] = [None, None, None, None]
        if frame.joints:
            metas[0] = next(iter(frame.joints.values())).meta
        if frame.load_cell is not None:
            rec["load_cell"] = frame.load_cell.as_array()
            metas[1] = frame.load_cell.meta
        if frame.insole is not None:
            ins = frame.insole
            cells = rec["insole_cells_kpa"]
            n = min(cells.shape[0], ins.cells_kpa.shape[0])
            cells[:n] = ins.cells_kpa[:n]
            rec["insole_fz_n"] = ins.fz_n
            rec["insole_my_nm"] = ins.my_nm
            rec["insole_cop_m"] = (ins.cop_x_m, ins.cop_y_m)
            metas[2] = ins.meta
        if frame.imu is not None:
            rec["imu_quat_wxyz"] = frame.imu.quat_wxyz
            rec["imu_gyro_rad_s"] = frame.imu.gyro_rad_s
            rec["imu_accel_m_s2"] = frame.imu.accel_m_s2
            metas[3] = frame.imu.meta
        for i, meta in enumerate(metas):
            if meta is None:
                rec["sensor_seq"][i] = -1
                rec["sensor_health"][i] = int(Health.STALE)
            else:
                rec["sensor_seq"][i] = meta.seq
                rec["sensor_t_sample_s"][i] = meta.t_sample_s
                rec["sensor_health"][i] = int(meta.health)

    # ------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self._stop_requested = True
        self.stop_reason = self.stop_reason or reason
        self.scheduler.request_stop()

    def run(self, max_ticks: int | None = None) -> dict[str, Any]:
        """Start devices, run the scheduler, stop devices; returns the summary."""
        saved = save_realtime_state()
        report = apply_realtime_settings(self.config.scheduler.rt) if self.scheduler.realtime else None
        self.hal.start()
        ticks = 0
        try:
            ticks = self.scheduler.run(self.tick, max_ticks)
        except StopLoop as exc:
            self.stop_reason = str(exc)
            self._event(self.t, "overrun_stop", str(exc), "loop")
        finally:
            try:
                self.manager.deactivate()
            finally:
                self.hal.stop()
                restore_realtime_state(saved)  # an in-process caller gets its old scheduling back
        summary = self.summary(ticks)
        if report is not None:
            summary["realtime"] = {"applied": list(report.applied), "not_applied": list(report.not_applied)}
        return summary

    def close(self) -> None:
        if self.telemetry is not None:
            self.telemetry.close()
            self.telemetry = None
        if self.mailbox is not None:
            self.mailbox.close()
            self.mailbox = None

    def _device_summary(self) -> list[dict[str, Any]]:
        # HAL layers that time sample -> snapshot latency (emulated, hardware) expose `latency`
        latency_log = getattr(self.hal, "latency", None)
        latency = latency_log.report() if latency_log is not None else {}
        devices = []
        for d in self._last_devices:
            entry: dict[str, Any] = {"name": d.name, "health": Health(d.health).name.lower(), "rate_hz": d.rate_hz,
                                     "age_ms": d.age_s * 1e3, "received": d.received, "lost": d.lost,
                                     "errors": d.errors}
            if d.name in latency:
                entry["latency_ms"] = latency[d.name]
            devices.append(entry)
        return devices

    def summary(self, ticks: int) -> dict[str, Any]:
        valid = self.stats.valid()
        loop_duration = ticks * self.dt
        elapsed = self.scheduler.wall_elapsed_s if self.scheduler.realtime else loop_duration
        result: dict[str, Any] = {
            "ticks": ticks,
            "duration_s": loop_duration,
            "wall_s": self.scheduler.wall_elapsed_s,
            "target_rate_hz": self.rate_hz,
            "rate_hz": ticks / elapsed if elapsed > 0 else 0.0,
            "realtime_paced": self.scheduler.realtime,
            "real_time_factor": loop_duration / self.scheduler.wall_elapsed_s if self.scheduler.wall_elapsed_s else None,
            "overruns": self.stats.overruns,
            "lateness_us": TimingStats.percentiles(self.stats.lateness_us[valid]),
            "stages_us": {name: TimingStats.percentiles(self.stats.stages_us[valid, i])
                          for i, name in enumerate(STAGES)},
            "world_us": TimingStats.percentiles(self.world_us[valid]),
            "safety_events": self.events,
            "events_dropped": self.events_dropped,
            "stop_reason": self.stop_reason or "completed",
            "hal_mode": self.config.hal.mode,
            "devices": self._device_summary(),
        }
        if self.config.gait is not None:
            result["walking"] = self.walking.summary()
        return result
