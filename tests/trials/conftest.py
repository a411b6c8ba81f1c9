"""Fixtures for trial tests: a run config file and recorder subprocesses."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.trials.synthetic import REPO


def write_config(path: Path, telemetry_name: str, extra: str = "") -> Path:
    """A standin-HAL run config with absolute data paths (works from tmp dirs)."""
    path.write_text(
        f"device: {REPO / 'configs/devices/ampro3.yaml'}\n"
        f"subject: {REPO / 'configs/subjects/subject1.yaml'}\n"
        "hal: {mode: standin}\n"
        "controllers:\n"
        "  knee: {type: joint_pd, params: {kp_nm_rad: 40.0, kd_nm_s_rad: 2.0, setpoint_rad: 0.5,"
        " amplitude_rad: 0.3, frequency_hz: 0.5}}\n"
        "  ankle: {type: joint_pd, params: {kp_nm_rad: 60.0, kd_nm_s_rad: 2.0, setpoint_rad: 0.0}}\n"
        "scheduler: {rate_hz: 500, realtime: true}\n"
        "recording: {flush_interval_s: 0.25}\n"
        "trial: {operator: tester, site: lab}\n"
        f"telemetry: {{name: {telemetry_name}}}\n" + extra)
    return path


def record_trial(base: Path, telemetry_prefix: str, extra: str, timeout_s: float) -> Path:
    """A trial recorded by the real loop and recorder (``prosthesis run --record``) on
    :func:`write_config`'s config plus ``extra``: the trial directory it printed."""
    import uuid

    config = write_config(base / "run.yaml", f"{telemetry_prefix}{os.getpid()}_{uuid.uuid4().hex[:6]}", extra)
    result = subprocess.run([sys.executable, "-m", "framework.cli", "run", str(config), "--record",
                             str(base / "trials")], capture_output=True, text=True, cwd=REPO,
                            timeout=timeout_s, check=True)
    return Path(result.stdout.splitlines()[0].split("=", 1)[1])


@pytest.fixture
def config_file(tmp_path: Path, telemetry_name: str) -> Path:
    return write_config(tmp_path / "run.yaml", telemetry_name)


class RecorderProcess:
    def __init__(self, config: Path, directory: Path, *extra: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "framework.trial.recorder", str(config), "--dir", str(directory),
             "--attach-timeout", "60", *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
            start_new_session=True)
        assert self.proc.stdout is not None
        first = self.proc.stdout.readline().strip()
        assert first.startswith("trial_dir="), (first, self.proc.stderr.read() if self.proc.stderr else "")
        self.trial_dir = Path(first.split("=", 1)[1])

    def wait_attached(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        assert line.startswith("attached="), line
        return line

    def finish(self, timeout: float = 30.0) -> str:
        out, err = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 0, err
        return out

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


@pytest.fixture
def recorders() -> Iterator[list[RecorderProcess]]:
    started: list[RecorderProcess] = []
    yield started
    for rec in started:
        rec.kill()
