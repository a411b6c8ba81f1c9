"""The control loop: one tick is read -> estimate -> control -> safety ->
write -> publish, readable in :meth:`ControlLoop.tick`.

Nothing else runs in this process: the dashboard and the recorder read the
telemetry ring from their own processes and talk back through the mailbox.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from collections.abc import Callable
from types import MappingProxyType
from typing import Any, Protocol

import numpy as np

import hal
from framework.config.models import RunConfig
from framework.manager import ControllerManager, SlotRuntime, TickDecision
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
from framework.services import ServiceSet, StopRequest
from framework.signals import (
    Domain,
    EstimatedState,
    Health,
    QpStatus,
    SensorFrame,
    make_estimated_state,
    make_joint_command,
)
from framework.telemetry import STAGES, MailboxServer, TelemetryWriter, empty_tick
from framework.telemetry import commands as cmds
from framework.telemetry.metadata import KIND_INPUTS, RunMetadata
from framework.telemetry.pack import (
    RecordBuffer,
    SlotState,
    TickSnapshot,
    pack_tick,
    use_compiled_writer,
)
from framework.telemetry.record import MAX_DEVICES, TICK_DTYPE
from framework.trial.scoring import MIN_DOMAIN_S, StepCounter, score_arrays
from hal.interfaces import HardwareLayer

log = logging.getLogger(__name__)

JOINTS = ("knee", "ankle")
_NAN3 = np.full(3, math.nan)  # copied per tick: np.full is a Python-level function (~1 us)
_NON_STANCE = Domain.NON_STANCE
_FALLBACK = int(SafetyFlag.FALLBACK)
_CONTROLLER_FAILED = int(SafetyFlag.CONTROLLER_FAILED)
_DRIVES_LOST = int(SafetyFlag.DRIVES_LOST)
MAX_SUMMARY_EVENTS = 2000
_NO_INPUTS: frozenset[str] = frozenset()
#: commands the manager answers with their outcome (a swap once applied, later in the tick;
#: a gain change after its build), not the loop when it reads them
_ANSWERED_LATER = (cmds.SetParams, cmds.Swap)
_ESTIMATE_FAILED = frozenset({"load_cell", "insole", "imu"})
_NOT_APPLICABLE = int(QpStatus.NOT_APPLICABLE)
#: the joint-only estimate's constant record values: domain, phase, in_contact (R_DOMAIN ...
#: R_IN_CONTACT); est_ground (the NaN triple) and socket_wrench (zeros), R_EST_GROUND ...
_JOINT_ONLY_SCALARS = [int(_NON_STANCE), 0.0, int(False)]
_JOINT_ONLY_WRENCHES = _NAN3.tolist() + np.zeros(3).tolist()


class Estimator(Protocol):
    def update(self, frame: SensorFrame) -> EstimatedState: ...


class JointOnlyEstimator:
    """For runs without a gait (bench stand): joints only, socket fixed."""

    def __init__(self) -> None:
        self._record: list[Any] | None = None

    def bind_record(self, values: list[Any] | None) -> bool:
        """Opt in to the tick record buffer: :meth:`update` stores the estimate's record
        values (``q`` ... ``socket_wrench``) into ``values`` as it makes them. A subclass
        that makes its estimate its own way does not store: not bound."""
        bound = values is not None and type(self).update is JointOnlyEstimator.update
        self._record = values if bound else None
        return bound

    def update(self, frame: SensorFrame) -> EstimatedState:
        q = np.zeros(5)
        qd = np.zeros(5)
        joints = frame.joints
        knee, ankle = joints.get("knee"), joints.get("ankle")  # JOINTS, unrolled
        kp = kv = ap = av = 0.0
        if knee is not None:
            q[3] = kp = knee.position_rad
            qd[3] = kv = knee.velocity_rad_s
        if ankle is not None:
            q[4] = ap = ankle.position_rad
            qd[4] = av = ankle.velocity_rad_s
        record = self._record
        if record is not None:
            # as pack.py packs the estimate: q, qd, domain, phase, in_contact; a value stored in
            # q went through the same double conversion struct makes (one that numpy takes and
            # struct refuses, e.g. a numeric string, sends the tick to pack_tick)
            record[3:16] = [0.0, 0.0, 0.0, kp, ap, 0.0, 0.0, 0.0, kv, av, *_JOINT_ONLY_SCALARS]
            record[74:80] = _JOINT_ONLY_WRENCHES
        return make_estimated_state(frame.t_s, q, qd, _NON_STANCE, 0.0, np.zeros(3), _NAN3.copy(), False,
                                    bool(joints))


def build_estimator(config: RunConfig) -> Estimator:
    if config.gait is None:
        return JointOnlyEstimator()
    from framework.estimation import Estimator as GaitEstimator

    estimator: Estimator = GaitEstimator(config.device, config.gait, config.scheduler.rate_hz, config.estimation)
    return estimator


class WalkingLog:
    """The knee tracking history of a walking run, and its steps counted online by
    the trial scoring's :class:`StepCounter` (``steps`` counts both legs, as
    cadence does; ``strides`` the prosthesis' own foot strikes)."""

    def __init__(self, capacity: int, rate_hz: float) -> None:
        self.capacity = capacity
        self.counter = StepCounter(round(MIN_DOMAIN_S * rate_hz))
        self.count = 0
        self.t = np.zeros(capacity)
        self.domain = np.zeros(capacity, dtype=np.uint8)
        self.knee = np.zeros(capacity)
        self.desired = np.zeros(capacity)

    @property
    def steps(self) -> int:
        return self.counter.steps

    def update(self, t: float, domain: int, knee: float, desired: float) -> None:
        self.counter.update(domain)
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

        return {"steps": self.counter.steps, "strides": self.counter.strikes,
                "knee_rmse_rad": {"stance": finite(score.stance_rmse_rad), "swing": finite(score.swing_rmse_rad)},
                "cycles_scored": score.cycles_scored, "warmup_cycles": score.warmup_cycles}


class ControlLoop:
    """Owns one run's per-tick flow. Build with :meth:`from_config`.

    ``hal`` holds the devices; ``services`` what runs beside them (the
    simulated world, the emulator process), stepped once per tick after the
    write. The loop does not know what the services are.
    """

    def __init__(self, config: RunConfig, hal: HardwareLayer, estimator: Estimator,
                 manager: ControllerManager, telemetry: TelemetryWriter | None,
                 mailbox: MailboxServer | None, services: ServiceSet | None = None) -> None:
        self.config = config
        self.hal = hal
        self.services = services if services is not None else ServiceSet()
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
        # the torques written last tick, for the controllers' slew window: a live read-only view
        # of the safety layer's own record, so no plugin can move the reference it slews from
        self._applied = MappingProxyType(self.safety.previous)
        self.scheduler = Scheduler(self.rate_hz, config.paced_realtime, config.scheduler.spin_us,
                                   config.scheduler.overrun_policy, config.scheduler.max_consecutive_overruns,
                                   n_stages=len(STAGES))
        self.stats: TimingStats = self.scheduler.stats
        self.blank = empty_tick()
        self.rec = empty_tick()
        # paced, every period starts with cold caches, where numpy's element writes measured
        # faster than the compiled writer; unpaced (lockstep), the compiled one is faster
        use_compiled_writer(self.rec, self.blank, not self.scheduler.realtime)
        # the tick record buffer (docs/architecture.md): when the layer and the estimator both
        # opt in, they store their record values as they make them and the loop packs the
        # list in one struct call instead of gathering a snapshot; otherwise pack_tick
        self._record: RecordBuffer | None = None
        self.use_record_buffer(True)
        self.world_us = np.zeros(self.stats.capacity)
        self.events: list[dict[str, Any]] = []
        self.events_dropped = 0
        self.walking = WalkingLog(self.stats.capacity, self.rate_hz)
        # without a gait the estimate is always non-stance: no step is ever counted and the
        # summary has no walking part, so the log is not kept (the record's steps stay 0)
        self._walking_on = config.gait is not None
        self.stop_requests: list[StopRequest] = []
        self.trial_active = False
        self.stop_reason = ""
        self.seq = 0
        self.t = 0.0
        self._activated = False
        self._stop_requested = False
        self._last_publish_us = 0.0
        self._slot_names = {slot: names for slot, names in manager.controller_names().items()}
        # the joint slots in record order; their SlotState list is rebuilt only when a
        # slot's active controller or fallback state changed (a swap, a fallback edge)
        self._joint_slots = [(JOINTS.index(name), runtime) for name, runtime in manager.slots.items()
                             if name in JOINTS]
        self._slot_seen = -1  # SlotRuntime.changes when the list was built (-1: never)
        self._slot_cache: list[SlotState] = []
        self._slot_stored: list[SlotState] | None = None  # the slot list _slot_values were made from
        self._slot_values: list[Any] = []
        self._slot_blank = -1
        self._last_devices: tuple[Any, ...] = ()
        self._failing: set[str] = set()
        self._failure_run = 0
        self._handlers: dict[type[cmds.CommandBase], Callable[[float, Any, str], str | None]] = {
            cmds.Estop: self._on_estop, cmds.Reset: self._on_reset, cmds.Swap: self._on_swap,
            cmds.SetParams: self._on_set_params, cmds.Mark: self._on_mark,
            cmds.TrialStart: self._on_trial_start, cmds.TrialStop: self._on_trial_stop,
            cmds.TrialMeta: self._on_trial_meta, cmds.Stop: self._on_stop,
        }

    @classmethod
    def from_config(cls, config: RunConfig, registry: Registry | None = None,
                    telemetry: bool = True) -> ControlLoop:
        registry = registry or default_registry()
        manager = ControllerManager(config, registry)
        services = ServiceSet()
        devices = hal.open(config, services, registry)
        writer: TelemetryWriter | None = None
        mailbox: MailboxServer | None = None
        try:
            estimator = build_estimator(config)
            if telemetry:
                writer = TelemetryWriter(config.telemetry.name, config.telemetry.capacity, {})
                mailbox = MailboxServer(config.telemetry.name)
            loop = cls(config, devices, estimator, manager, writer, mailbox, services)
            if writer is not None:
                writer.ticks.set_metadata(loop.metadata().to_dict())
        except BaseException:
            # what hal.open opened (devices, the emulator process) and the telemetry made so
            # far would otherwise outlive the failed build: nobody else holds them
            if mailbox is not None:
                with contextlib.suppress(Exception):
                    mailbox.close()
            if writer is not None:
                with contextlib.suppress(Exception):
                    writer.close()
            devices.stop()  # never raises (HardwareLayer.stop reaches every device)
            services.stop()  # never raises
            raise
        return loop

    def use_record_buffer(self, on: bool) -> bool:
        """Pack through the tick record buffer when the layer and the estimator both take
        it (``on``), or always with :func:`pack_tick`. Returns whether the buffer is used."""
        self._record = None
        # an estimator or a layer without bind_record (any other implementation) does not store
        bind_estimator = getattr(self.estimator, "bind_record", None)
        bind_hal = getattr(self.hal, "bind_record", None)
        if on and bind_estimator is not None and bind_hal is not None and self.rec.dtype == TICK_DTYPE:
            try:
                buffer = RecordBuffer(self.rec, self.blank)
            except ValueError:  # the record is not the layout the buffer was written for
                buffer = None
            if buffer is not None and bind_hal(buffer.values) and bind_estimator(buffer.values):
                self._record = buffer
        if self._record is None:
            for bind in (bind_hal, bind_estimator):
                if bind is not None:
                    bind(None)
        return self._record is not None

    def metadata(self) -> RunMetadata:
        devices = self.hal.devices()[:MAX_DEVICES]
        truth_source = next((s.name for s in self.services if s.truth() is not None), None)
        return RunMetadata(
            slots=list(self.manager.order), controllers=self._slot_names,
            takeovers=self.manager.takeovers(), joints=list(self.joint_names),
            devices=[d.name for d in devices], device_inputs=[KIND_INPUTS.get(d.kind, "other") for d in devices],
            rate_hz=self.rate_hz, mode=self.config.hal.mode, config_file=self.config.source_file,
            services=self.services.names, truth_source=truth_source, pid=os.getpid(),
            started_wall_ns=time.time_ns(), telemetry=self.config.telemetry.name)

    # ------------------------------------------------------------------
    def tick(self, index: int, t: float, lateness_us: float) -> bool:
        """One control period: commands, read, estimate, control, safety, write;
        then the services step to the next tick and the record is published.

        Every stage is guarded: an exception becomes a ``stage_failed`` event (on its
        first tick), the affected input counts as faulted (a failed read: no joints,
        so zero torque and drives disabled; a failed estimate: every input but the
        joints, so the fallbacks run), and the loop goes on. After
        ``scheduler.max_consecutive_stage_failures`` failing ticks in a row the run
        ends in a controlled stop (drives disabled, summary written).
        """
        clock = time.perf_counter
        stats_index = self.stats.record(lateness_us)
        self.t = t
        failed: list[str] = []
        t0 = clock()
        record = self._record
        if record is not None:
            record.begin()  # this tick's values start as the blank's
        try:
            self._handle_commands(t)
        except Exception as exc:
            failed.append(self._stage_failed(t, "commands", exc))
        try:
            frame = self.hal.read(t)
        except Exception as exc:
            failed.append(self._stage_failed(t, "read", exc))
            frame = SensorFrame(t, {}, None, None, None, self._last_devices)
        self._last_devices = frame.devices
        t1 = clock()
        try:
            state = self.estimator.update(frame)
            unusable_extra = _NO_INPUTS
        except Exception as exc:
            failed.append(self._stage_failed(t, "estimate", exc))
            state = JointOnlyEstimator().update(frame)
            unusable_extra = _ESTIMATE_FAILED
        t2 = clock()
        inputs_status = self.safety.check_inputs(frame)
        try:
            if not self._activated:
                self.manager.activate(state, t)
                self._activated = True
            self.manager.apply_pending(t, state)
            # the common tick: every input usable, no set built
            unusable = (inputs_status.unusable | unusable_extra
                        if inputs_status.stale or inputs_status.faulted or unusable_extra else _NO_INPUTS)
            decision = self.manager.update_from(t, self.dt, state, frame, self._applied, unusable)
        except Exception as exc:  # the manager guards each controller; this is the manager itself
            failed.append(self._stage_failed(t, "control", exc))
            decision = TickDecision(dict.fromkeys(self.joint_names, 0.0), {}, set(), set(self.manager.order))
        t3 = clock()
        # plain ints: an IntFlag operation builds an enum member (about 1 us each)
        extra = (_FALLBACK if decision.fallback_slots else 0) | (_CONTROLLER_FAILED if decision.failed_slots else 0)
        try:
            torques, enabled, flags = self.safety.apply(t, decision.torques, frame, inputs_status, extra)
        except Exception as exc:
            failed.append(self._stage_failed(t, "safety", exc))
            torques, enabled = dict.fromkeys(self.joint_names, 0.0), False
            flags = SafetyFlag(extra | _DRIVES_LOST)
        t4 = clock()
        try:
            self.hal.write(make_joint_command(t, torques, enabled))  # signals._maker: the class's frame
        except Exception as exc:
            failed.append(self._stage_failed(t, "write", exc))
        t5 = clock()
        keep = True
        try:
            self.services.step(t + self.dt)  # lockstep services move one period; timed apart from the stages
            keep = self._collect_notices(t)
        except Exception as exc:
            failed.append(self._stage_failed(t, "services", exc))
        t_world = clock()
        stages = ((t1 - t0) * 1e6, (t2 - t1) * 1e6, (t3 - t2) * 1e6, (t4 - t3) * 1e6, (t5 - t4) * 1e6,
                  self._last_publish_us)
        try:
            if self._walking_on:
                self.walking.update(t, int(state.domain), self._knee(frame), self._knee_desired(decision))
            truth = self.services.truth()
            # the buffer holds what the layer and the estimator stored this tick only if both
            # ran (no stage failed) and the frame was joints-only; a truth sample is packed here
            if (record is None or failed or truth is not None or not self._store_tick(
                    record.values, t, decision, torques, int(flags), lateness_us, stages)
                    or not record.commit()):
                pack_tick(self.rec, self.blank, TickSnapshot(
                    self.seq, t, time.time_ns(), frame, state, decision.outputs, decision.torques, torques,
                    self._slot_states(), int(flags), self.safety.estopped, self.trial_active, lateness_us,
                    self.stats.overruns, self.walking.steps, stages, truth[1] if truth is not None else None))
            if self.telemetry is not None:
                self.telemetry.ticks.publish(self.rec)
            self._publish_events(t)
        except Exception as exc:
            failed.append(self._stage_failed(t, "publish", exc))
        t6 = clock()
        self._last_publish_us = (t6 - t_world) * 1e6
        self.stats.stages_us[stats_index] = (*stages[:5], self._last_publish_us)
        self.world_us[stats_index % self.world_us.shape[0]] = (t_world - t5) * 1e6
        self.seq += 1
        if not self._track_failures(t, failed):
            return False
        if self.config.duration_s is not None and t + self.dt >= self.config.duration_s - 1e-9:
            self.stop_reason = self.stop_reason or "duration reached"
            return False
        return keep and not self._stop_requested

    def _stage_failed(self, t: float, stage: str, exc: Exception) -> str:
        if stage not in self._failing:
            log.error("tick stage %s failed: %s: %s", stage, type(exc).__name__, exc)
            with contextlib.suppress(Exception):  # the event path itself may be what broke
                self._event(t, "stage_failed", f"{stage}: {type(exc).__name__}: {exc}"[:192], "loop")
        self._failing.add(stage)
        return stage

    def _track_failures(self, t: float, failed: list[str]) -> bool:
        """Recovered stages get an event; too many failing ticks in a row end the run."""
        if not failed and not self._failing:  # the common tick: nothing failing, nothing to recover
            self._failure_run = 0
            return True
        for stage in sorted(self._failing - set(failed)):
            self._failing.discard(stage)
            with contextlib.suppress(Exception):
                self._event(t, "stage_recovered", stage, "loop")
        self._failure_run = self._failure_run + 1 if failed else 0
        if self._failure_run >= self.config.scheduler.max_consecutive_stage_failures:
            self.stop_reason = (f"stage failures: {', '.join(sorted(set(failed)))} failed "
                                f"{self._failure_run} ticks in a row")
            with contextlib.suppress(Exception):
                self._event(t, "controlled_stop", self.stop_reason[:192], "loop")
            return False
        return True

    def _store_tick(self, values: list[Any], t: float, decision: TickDecision, torques: dict[str, float],
                    flags: int, lateness_us: float, stages: tuple[float, ...]) -> bool:
        """The loop's own record values into the buffer, as ``pack.py`` packs them from a
        snapshot (the controllers' outputs, the torques, the slots and the tick's counters).
        False: a slot state the buffer does not place (pack_tick decides)."""
        values[0], values[1], values[2] = self.seq, t, time.time_ns()
        knee_output = None
        for output in decision.outputs.values():  # a later output's values win, as in pack.py
            desired = output.desired_rad
            if desired:
                if "knee" in desired:
                    values[23], values[25] = desired["knee"], output.desired_vel_rad_s.get("knee", math.nan)
                if "ankle" in desired:
                    values[24], values[26] = desired["ankle"], output.desired_vel_rad_s.get("ankle", math.nan)
            if "knee" in output.torque_nm:
                knee_output = output
            if output.contact_domain >= 0:
                values[16] = output.contact_domain
        if knee_output is not None:
            values[31:38] = (knee_output.clf_v, knee_output.clf_vdot, knee_output.clf_bound, knee_output.delta,
                             int(knee_output.qp_status), knee_output.qp_iterations, knee_output.solve_time_s * 1e6)
        else:
            values[35] = _NOT_APPLICABLE
        ctrl = decision.torques
        values[27:31] = (ctrl.get("knee", 0.0), ctrl.get("ankle", 0.0), torques.get("knee", 0.0),
                         torques.get("ankle", 0.0))
        slots = self._slot_states()
        record = self._record
        blank_reads = record.blank_reads if record is not None else -1
        # the slots' record values change with the list (or a blank read again) only
        if slots is not self._slot_stored or blank_reads != self._slot_blank:
            self._slot_blank = blank_reads
            stored = values[38:42]
            for slot in slots:
                index = slot.joint_index
                if index != 0 and index != 1:
                    return False
                stored[index], stored[2 + index] = slot.active_index, slot.fallback_active
            self._slot_stored, self._slot_values = slots, stored
        values[38:42] = self._slot_values
        values[104:116] = (*stages, lateness_us, self.stats.overruns, flags, self.safety.estopped,
                           self.trial_active, self.walking.steps)
        return True

    @staticmethod
    def _knee(frame: SensorFrame) -> float:
        knee = frame.joints.get("knee")
        return knee.position_rad if knee is not None else math.nan

    @staticmethod
    def _knee_desired(decision: TickDecision) -> float:
        for output in decision.outputs.values():
            if "knee" in output.desired_rad:
                return output.desired_rad["knee"]
        return math.nan

    def _slot_states(self) -> list[SlotState]:
        """The joint slots' states; the same list object until one of them changes (the
        list is never mutated: a change builds a new one)."""
        changes = SlotRuntime.changes  # moves whenever a slot's active name or fallback changed
        if changes == self._slot_seen:
            return self._slot_cache
        self._slot_seen = changes
        self._slot_cache = [SlotState(index, runtime.names.index(runtime.active_name), runtime.fallback_active)
                            for index, runtime in self._joint_slots]
        return self._slot_cache

    # -- commands -----------------------------------------------------------
    def _handle_commands(self, t: float) -> None:
        if self.mailbox is None:
            return
        for command in self.mailbox.poll():
            name = cmds.command_name(command)
            who = f"operator:{command.who}"[:32]
            error = self.mailbox.refusal(command) or self._handlers[type(command)](t, command, who)
            if error is None and type(command) in _ANSWERED_LATER:
                continue  # queued (a gain change for its build): the manager answers with the outcome
            kind = "command_rejected" if error else "command_applied"
            self._event(t, kind, f"{command.id} {name}{': ' + error if error else ''}", command.who,
                        ref=command.id)
        if self.mailbox.rejected:
            for _raw, why in self.mailbox.rejected:
                self._event(t, "command_rejected", f"malformed: {why}", "mailbox")
            self.mailbox.rejected.clear()

    def _on_estop(self, t: float, command: cmds.Estop, who: str) -> str | None:
        self.safety.estop(t, command.reason, who)
        return None

    def _on_reset(self, t: float, command: cmds.Reset, who: str) -> str | None:
        return None if self.safety.reset(t, who) else "not e-stopped"

    def _on_swap(self, t: float, command: cmds.Swap, who: str) -> str | None:
        return self.manager.request_swap(command.slot, command.type, who, ref=command.id, source=command.who)

    def _on_set_params(self, t: float, command: cmds.SetParams, who: str) -> str | None:
        return self.manager.request_params(command.slot, dict(command.params), who, command.type,
                                           ref=command.id, source=command.who)

    def _on_mark(self, t: float, command: cmds.Mark, who: str) -> str | None:
        self._event(t, "mark", command.note, who)
        return None

    def _on_trial_start(self, t: float, command: cmds.TrialStart, who: str) -> str | None:
        if self.trial_active:
            return "trial already running"
        self.trial_active = True
        self._event(t, "trial_start", command.note, who)
        return None

    def _on_trial_stop(self, t: float, command: cmds.TrialStop, who: str) -> str | None:
        if not self.trial_active:
            return "no trial running"
        self.trial_active = False
        self._event(t, "trial_stop", command.note, who)
        return None

    def _on_trial_meta(self, t: float, command: cmds.TrialMeta, who: str) -> str | None:
        # one event per field, so no field is ever cut into invalid JSON
        for key, value in command.fields.items():
            self._event(t, "trial_meta", f"{key}={'' if value is None else value}", who)
        return None

    def _on_stop(self, t: float, command: cmds.Stop, who: str) -> str | None:
        self._stop_requested = True
        self.stop_reason = f"stop requested by {command.who}"
        return None

    # -- services, events -----------------------------------------------------
    def _collect_notices(self, t: float) -> bool:
        """Service events into the record; a stop request ends the run this tick."""
        events, stops = self.services.drain()
        hal_events = self.hal.drain_events()
        if hal_events:
            events = [("hal", ev) for ev in hal_events] + events
        for source, event in events:
            self._event(t, event.kind, event.detail, source)
        for stop in stops:
            self.stop_requests.append(stop)
            self._event(t, stop.kind, stop.reason, stop.source)
            self.stop_reason = self.stop_reason or f"{stop.kind}: {stop.reason}"
        return not stops

    def _event(self, t: float, kind: str, detail: str, source: str, ref: str = "") -> None:
        if len(self.events) < MAX_SUMMARY_EVENTS:
            entry = {"t": round(t, 6), "kind": kind, "detail": detail, "source": source}
            if ref:
                entry["ref"] = ref
            self.events.append(entry)
        else:
            self.events_dropped += 1
        if self.telemetry is not None:
            self.telemetry.event(t, self.seq, kind, source, detail, time.time_ns(), ref)

    def _publish_events(self, t: float) -> None:
        safety_events, manager_events = self.safety.drain_events(), self.manager.drain_events()
        if not safety_events and not manager_events:  # the common tick
            return
        pending: list[SafetyEvent] = safety_events + manager_events
        for ev in pending:
            self._event(t if math.isnan(ev.t) else ev.t, ev.kind, ev.detail, ev.source, ev.ref)

    # ------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        self._stop_requested = True
        self.stop_reason = self.stop_reason or reason
        self.scheduler.request_stop()

    def run(self, max_ticks: int | None = None) -> dict[str, Any]:
        """Start devices, run the scheduler, stop devices; returns the summary."""
        saved = save_realtime_state()
        report = apply_realtime_settings(self.config.scheduler.rt) if self.scheduler.realtime else None
        self.services.start()
        try:
            self.hal.start()
        except Exception:
            self.services.stop()
            raise
        ticks = 0
        try:
            ticks = self.scheduler.run(self.tick, max_ticks)
        except StopLoop as exc:
            self.stop_reason = str(exc)
            self._event(self.t, "overrun_stop", str(exc), "loop")
        finally:
            try:
                self.manager.deactivate()
                with contextlib.suppress(Exception):  # a plugin's failed deactivate is in the summary
                    self._publish_events(self.t)
            finally:
                self.hal.stop()
                self.services.stop()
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
        latency = self.hal.latency_report()
        devices = []
        for d in self._last_devices:
            entry: dict[str, Any] = {"name": d.name, "health": Health(d.health).name.lower(), "rate_hz": d.rate_hz,
                                     "age_ms": d.age_s * 1e3, "received": d.received, "lost": d.lost,
                                     "errors": d.errors, "reason": d.reason}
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
            "services": self.services.names,
            "stop_requests": [{"kind": r.kind, "reason": r.reason, "source": r.source}
                              for r in self.stop_requests],
            "devices": self._device_summary(),
        }
        if self.config.gait is not None:
            result["walking"] = self.walking.summary()
        return result
