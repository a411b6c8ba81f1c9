"""The recorder process against real telemetry rings: every tick, exact loss
accounting, normal stops and kill -9 of the whole process group."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from framework.config import load_config
from framework.telemetry import TelemetryReader, TelemetryWriter
from framework.trial.mcap_io import read_record
from framework.trial.model import RECORD_FILE, config_hash, load_trial_info
from tests.trials.conftest import RecorderProcess
from tests.trials.kill9 import assert_survives_kill, wait_for_ticks_on_disk
from tests.trials.synthetic import REPO, RING_METADATA, synthetic_ticks
from tests.trials.test_schemas import assert_ticks_equal
from tests.waiting import wait_until


def test_records_every_tick_and_event_then_finishes(config_file: Path, tmp_path: Path,
                                                    telemetry_name: str,
                                                    recorders: list[RecorderProcess]) -> None:
    writer = TelemetryWriter(telemetry_name, 8192, RING_METADATA)
    try:
        rec = RecorderProcess(config_file, tmp_path / "trials")
        recorders.append(rec)
        rec.wait_attached()
        ticks = synthetic_ticks(3000)
        for start in range(0, 3000, 250):
            for i in range(start, start + 250):
                writer.ticks.publish(ticks[i])
            writer.event(float(ticks["t_s"][start]), start, "mark", "operator:tester", f"m{start}", 1)
            if start == 0:  # it records while the trial runs: the first mark reaches trial.json
                wait_until(lambda: [e["detail"] for e in load_trial_info(rec.trial_dir).events] == ["m0"],
                           what="the first mark in trial.json")
    finally:
        writer.close()
    out = rec.finish()
    summary = json.loads(out.strip().splitlines()[-1].split("=", 1)[1])
    assert summary["ticks"] == 3000 and summary["ticks_lost"] == 0 and summary["events"] == 12
    data = read_record(rec.trial_dir / RECORD_FILE)
    assert data.complete and data.duplicates == {} and data.incomplete_ticks == 0
    assert_ticks_equal(data.ticks, ticks)
    assert [e["detail"] for e in data.events] == [f"m{s}" for s in range(0, 3000, 250)]
    info = load_trial_info(rec.trial_dir)
    assert info.trial_id == rec.trial_dir.name
    assert (info.subject, info.device, info.operator, info.site) == ("subject1", "ampro3", "tester", "lab")
    assert info.controllers == {"knee": "joint_pd", "ankle": "joint_pd"}
    assert info.config_hash == config_hash(load_config(config_file, check_plugins=False))
    assert info.stop_reason == "producer closed" and info.stop_utc is not None
    assert info.ticks_recorded == 3000 and len(info.events) == 12
    assert info.ring["controllers"]["knee"] == ["id_clf_qp", "zero_torque"]


def test_lost_records_are_reported_exactly(config_file: Path, tmp_path: Path, telemetry_name: str,
                                           recorders: list[RecorderProcess]) -> None:
    writer = TelemetryWriter(telemetry_name, 64, RING_METADATA)
    ticks = synthetic_ticks(500)
    try:
        for i in range(500):  # before the recorder attaches: only the last 64 survive
            writer.ticks.publish(ticks[i])
        rec = RecorderProcess(config_file, tmp_path / "trials")
        recorders.append(rec)
        rec.wait_attached()  # attached: it drains the ring even after the producer closes
    finally:
        writer.close()
    rec.finish()
    info = load_trial_info(rec.trial_dir)
    assert info.loss.ticks_lost == 436
    assert info.loss.tick_ranges == [(0, 435)]
    data = read_record(rec.trial_dir / RECORD_FILE)
    assert data.ticks["seq"].tolist() == list(range(436, 500))


def _start_producer(name: str, seconds: float = 60.0) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "tests.trials.synthetic", name, "--rate", "500",
                             "--seconds", str(seconds)], stdout=subprocess.PIPE, text=True,
                            cwd=REPO, process_group=0)  # its own group, for killpg
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    return proc


def _spawn_recorder_in_group(config: Path, directory: Path, pgid: int) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "framework.trial.recorder", str(config), "--dir",
                             str(directory), "--attach-timeout", "20"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, cwd=REPO, process_group=pgid)


@pytest.mark.slow
def test_sigterm_finishes_a_complete_file(config_file: Path, tmp_path: Path,
                                          telemetry_name: str) -> None:
    producer = _start_producer(telemetry_name)
    ring = TelemetryReader(telemetry_name)
    try:
        recorder = _spawn_recorder_in_group(config_file, tmp_path / "trials", producer.pid)
        assert recorder.stdout is not None
        trial_dir = Path(recorder.stdout.readline().strip().split("=", 1)[1])
        assert recorder.stdout.readline().startswith("attached=")
        wait_for_ticks_on_disk(tmp_path / "trials", 500, timeout_s=60)  # recording, mid-trial
        published = ring.ticks.write_seq  # the producer keeps publishing through the stop
        recorder.send_signal(signal.SIGTERM)
        assert recorder.wait(timeout=60) == 0
    finally:
        ring.close()
        os.killpg(producer.pid, signal.SIGKILL)
        producer.wait()
    data = read_record(trial_dir / RECORD_FILE)
    assert data.complete
    assert data.ticks["seq"].tolist() == list(range(len(data.ticks)))
    assert len(data.ticks) >= published  # it drains what was published before the signal
    assert load_trial_info(trial_dir).stop_reason == "stopped by signal"


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_kill9_of_the_whole_group_keeps_what_was_on_disk(
        config_file: Path, tmp_path: Path, telemetry_name: str, seed: int) -> None:
    # A random moment of a recorded trial, as a tick count (1.1-3.5 s at 500 Hz): after the
    # recorder attached (before that there is no recorder to keep anything; `prosthesis run`
    # starts ticking only then). The wall time a kill can cost: bench/trial_recorder.py.
    kill_after = int(np.random.default_rng(seed).integers(550, 1750))
    producer = _start_producer(telemetry_name)
    try:
        recorder = _spawn_recorder_in_group(config_file, tmp_path / "trials", producer.pid)
        assert recorder.stdout is not None
        trial_dir = Path(recorder.stdout.readline().strip().split("=", 1)[1])
        assert recorder.stdout.readline().startswith("attached=")
        before = wait_for_ticks_on_disk(tmp_path / "trials", kill_after, timeout_s=60)
    finally:
        os.killpg(producer.pid, signal.SIGKILL)
        producer.wait()
    recorder.wait(timeout=60)
    info = load_trial_info(trial_dir)  # still valid JSON after the kill
    assert info.stop_utc is None
    assert_survives_kill(read_record(trial_dir / RECORD_FILE), before)
