"""The structure's contracts: a loop that knows no simulator, one HAL factory over
entry points, services stepped by the loop, a record packed from a blank template,
typed commands and metadata, one step counter."""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import hal
from framework.config import load_config
from framework.loop import ControlLoop
from framework.registry import HAL_MODES, QP_BACKENDS, SIM_HUMANS, Registry, default_registry
from framework.services import ServiceEvent, ServiceSet, StopRequest, TruthSample
from framework.signals import DeviceHealth, Health, JointState, SampleMeta
from framework.telemetry import STAGES, TelemetryReader, decode_event
from framework.telemetry import commands as cmds
from framework.telemetry.mailbox import MailboxClient, MailboxError
from framework.telemetry.metadata import RunMetadata
from framework.trial.scoring import StepCounter, count_steps, debounce_domain
from hal.errors import HalModeError
from hal.interfaces import HardwareLayer, JointActuator
from tests.conftest import CONFIGS, REPO


def test_the_loop_imports_no_simulator_and_the_hardware_layer_holds_devices_only() -> None:
    code = ("import sys, framework.loop, framework.run, framework.cli; "
            "print(sorted(m for m in sys.modules if m.startswith('hal.sim')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO)
    assert out.stdout.strip() == "[]"
    fields = {f for f in HardwareLayer.__dataclass_fields__ if not f.startswith("_")}
    assert fields == {"joints", "load_cell", "insole", "imu", "extra_devices"}
    for gone in ("world", "truth", "advance", "world_events"):
        assert not hasattr(HardwareLayer, gone)


def test_every_pluggable_kind_is_an_entry_point_group() -> None:
    registry = default_registry()
    assert {"sim", "emulated", "hardware", "standin"} <= set(registry.names(HAL_MODES))
    assert {"scripted", "standing", "pinned"} <= set(registry.names(SIM_HUMANS))
    assert {"daqp_native", "quadprog", "proxqp"} <= set(registry.names(QP_BACKENDS))


class _LabJoint(JointActuator):
    """A lab's own device: a joint whose encoder stops after ``alive_ticks`` reads."""

    def __init__(self, name: str, alive_ticks: int) -> None:
        super().__init__(name)
        self.reads = 0
        self.alive_ticks = alive_ticks
        self.torque = 0.0

    def start(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def enable(self) -> None:
        pass

    def disable(self) -> None:
        self.torque = 0.0

    def latest(self) -> JointState | None:
        self.reads += 1
        if self.reads > self.alive_ticks:
            return None
        t = self.reads * 0.001
        return JointState(self.name, 0.1 * self.reads, 1.0, 0.5, SampleMeta(t, t, self.reads))

    def command_torque(self, torque_nm: float, now_s: float) -> None:
        self.torque = torque_nm

    def health(self, now_s: float) -> DeviceHealth:
        return DeviceHealth(self.name, Health.OK, 1000.0, 0.0, self.reads, 0, 0)


class _Mocap:
    """A lab's truth source that asks for a stop after ``stop_after`` steps."""

    name = "mocap"

    def __init__(self, stop_after: int) -> None:
        self.steps = 0
        self.stop_after = stop_after
        self.started = self.stopped = False

    def start(self) -> None:
        self.started = True

    def stop(self) -> None:
        self.stopped = True

    def step(self, t_next_s: float) -> None:
        self.steps += 1

    def truth(self) -> TruthSample:
        q = np.array([0.0, 0.9, 0.0, 0.1 * self.steps, 0.0])
        return TruthSample(self.steps * 0.001, q, np.zeros(5), np.array([1.0, 2.0, 3.0]), np.zeros(3), 0.05)

    def drain_events(self) -> list[ServiceEvent]:
        return [ServiceEvent("mocap_marker", f"step {self.steps}")] if self.steps == 2 else []

    def drain_stop_requests(self) -> list[StopRequest]:
        if self.steps == self.stop_after:
            return [StopRequest("subject_unsafe", "markers lost", self.name)]
        return []


def _lab_registry(alive_ticks: int, stop_after: int) -> tuple[Registry, dict[str, object]]:
    made: dict[str, object] = {}

    def open_lab(config: object, services: ServiceSet) -> HardwareLayer:
        mocap = _Mocap(stop_after)
        services.add(mocap)
        made["mocap"] = mocap
        made["knee"] = _LabJoint("knee", alive_ticks)
        return HardwareLayer(joints={"knee": made["knee"], "ankle": _LabJoint("ankle", 10**9)})  # type: ignore[dict-item]

    registry = Registry()
    registry.inject(HAL_MODES, "lab_rig", open_lab, distribution="lab-plugins")
    return registry, made


def test_a_labs_own_hal_mode_and_service_run_through_the_one_factory(telemetry_name: str) -> None:
    registry, made = _lab_registry(alive_ticks=3, stop_after=6)
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", "hal.mode=lab_rig",
                                                        f"telemetry.name={telemetry_name}"], check_plugins=False)
    loop = ControlLoop.from_config(config, registry, telemetry=False)
    assert loop.services.names == ["mocap"]
    summary = loop.run(max_ticks=100)
    mocap = made["mocap"]
    assert isinstance(mocap, _Mocap) and mocap.started and mocap.stopped
    # the service's stop request ended the run in the tick it was raised, with the summary written
    assert summary["ticks"] == 6
    assert summary["stop_reason"] == "subject_unsafe: markers lost"
    assert summary["stop_requests"] == [{"kind": "subject_unsafe", "reason": "markers lost", "source": "mocap"}]
    assert summary["services"] == ["mocap"]
    kinds = [(e["kind"], e["source"]) for e in summary["safety_events"]]
    assert ("mocap_marker", "mocap") in kinds and ("subject_unsafe", "mocap") in kinds
    # truth is recorded beside the estimate, from the service
    assert loop.rec["true_q"][3] == pytest.approx(0.6)


def test_the_record_never_carries_last_ticks_values(telemetry_name: str) -> None:
    registry, _made = _lab_registry(alive_ticks=3, stop_after=10**9)
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", "hal.mode=lab_rig",
                                                        f"telemetry.name={telemetry_name}"], check_plugins=False)
    loop = ControlLoop.from_config(config, registry, telemetry=False)
    loop.hal.start()
    records = []
    for i in range(5):
        loop.tick(i, i * loop.dt, 0.0)
        records.append(loop.rec.copy())
    loop.hal.stop()
    assert records[2]["joint_pos_rad"][0] == pytest.approx(0.3)
    for rec in records[3:]:  # the knee encoder went silent: NaN, not 0.3
        assert math.isnan(float(rec["joint_pos_rad"][0])) and math.isnan(float(rec["joint_vel_rad_s"][0]))
        assert math.isnan(float(rec["load_cell"][2])) and math.isnan(float(rec["insole_fz_n"]))
    # every stage of every tick is timed (publish: the previous tick's publish)
    assert all(float(r["stage_us"][i]) > 0.0 for r in records for i in range(5))
    assert all(float(r["stage_us"][5]) > 0.0 for r in records[1:])
    assert loop.summary(5)["stages_us"].keys() == set(STAGES)


def test_unknown_hal_mode_names_the_registered_ones(telemetry_name: str) -> None:
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false"], check_plugins=False)
    config = config.model_copy(update={"hal": config.hal.model_copy(update={"mode": "warp_drive"})})
    with pytest.raises(HalModeError, match=r"warp_drive.*known: .*emulated.*sim.*standin"):
        hal.open(config)


def test_commands_are_a_validated_tagged_union() -> None:
    swap = cmds.decode_command(b'{"cmd":"swap","id":"a1","who":"pt","slot":"knee","type":"pd"}')
    assert isinstance(swap, cmds.Swap) and (swap.slot, swap.type, swap.id) == ("knee", "pd", "a1")
    bad = {
        b'{"cmd":"mark","note":"' + b"x" * 161 + b'"}': "note",
        b'{"cmd":"mark","x":' + b"1" * 5000 + b"}": "invalid|integer",  # beyond 64 bits, unknown field
        b"[" * 4000 + b"]" * 4000: "nest|recursion|Expected|object|invalid",  # nesting
        b'{"cmd":"swap","slot":"knee"}': "type",
        b'{"cmd":"estop","reason":"x","extra":1}': "extra",
        b'{"cmd":"launch"}': "unknown command",
        b"\xff\xfe": "not JSON",
        b'{"cmd":"set_params","slot":"knee","params":{}}': "params",
    }
    for raw, needle in bad.items():
        with pytest.raises(cmds.CommandError, match=needle):
            cmds.decode_command(raw)
    with pytest.raises(MailboxError, match="note"):  # the client judges as the loop does, before sending
        MailboxClient("nobody").send("mark", note="y" * 500)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_no_datagram_raises_anything_but_a_command_error(raw: bytes) -> None:
    with contextlib.suppress(cmds.CommandError):  # anything else fails the test
        cmds.decode_command(raw)


def test_answers_carry_the_command_id_and_metadata_is_typed(telemetry_name: str) -> None:
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false",
                                                        f"telemetry.name={telemetry_name}"])
    loop = ControlLoop.from_config(config, telemetry=True)
    try:
        reader = TelemetryReader(telemetry_name)
        meta = RunMetadata.from_dict(reader.ticks.metadata())
        assert meta.devices == ["knee", "ankle"] and meta.device_inputs == ["joints", "joints"]
        assert meta.services == ["bench_stand"] and meta.mode == "standin" and meta.rate_hz == 1000.0
        client = MailboxClient(telemetry_name)
        mark_id = client.send("mark", who="clinician", note="pain 2/10")
        reset_id = client.send("reset", who="clinician")
        meta_id = client.send("trial_meta", who="clinician", fields={"shoe": "trainer", "speed": 1.1})
        loop.tick(0, 0.0, 0.0)
        events = [decode_event(r) for r in reader.events.read(0).records]
        answers = {e["ref"]: e["kind"] for e in events if e["kind"].startswith("command_")}
        assert answers == {mark_id: "command_applied", reset_id: "command_rejected", meta_id: "command_applied"}
        metas = sorted(e["detail"] for e in events if e["kind"] == "trial_meta")
        assert metas == ["shoe=trainer", "speed=1.1"]
        reader.close()
    finally:
        loop.close()
    assert msgspec.json.decode(msgspec.json.encode(meta.to_dict()), type=RunMetadata) == meta


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 1), st.integers(1, 25)), max_size=40), st.integers(1, 20))
def test_online_step_counter_matches_offline_debounce(runs: list[tuple[int, int]], min_run: int) -> None:
    domain = np.repeat([r[0] for r in runs], [r[1] for r in runs]).astype(np.int64)
    debounced = debounce_domain(domain, min_run)
    changes = int(np.count_nonzero(np.diff(debounced))) if domain.size else 0
    strikes = int(np.count_nonzero((debounced[1:] == 0) & (debounced[:-1] == 1))) if domain.size else 0
    counter = StepCounter(min_run)
    for value in domain.tolist():
        counter.update(value)
    assert (counter.steps, counter.strikes) == (changes, strikes)
    assert count_steps(domain, min_run) == strikes
