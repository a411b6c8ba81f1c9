"""The CLI's machine-readable contract: `run --json` prints one JSON object as
the last stdout line with the names other tools rely on."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import CONFIGS


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "framework", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_run_json_summary_at_1khz_realtime(telemetry_name: str) -> None:
    proc = run_cli("run", str(CONFIGS / "bench_stand.yaml"), "--duration", "2", "--set", "scheduler.rate_hz=1000",
                   "--set", f"telemetry.name={telemetry_name}", "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["ticks"] == 2000
    assert summary["target_rate_hz"] == 1000
    assert summary["realtime_paced"] is True
    assert summary["duration_s"] == 2.0
    # Paced, not free-running: 2000 ticks at 1 kHz take at least their 2 s of wall time (a
    # loaded machine only adds to that). How close to 1 kHz it runs is bench/loop_jitter.py's.
    assert summary["wall_s"] >= 2.0 - 1e-6
    assert summary["rate_hz"] == pytest.approx(summary["ticks"] / summary["wall_s"])
    for key in ("p50", "p99", "max"):
        assert summary["lateness_us"][key] >= 0
    assert set(summary["stages_us"]) == {"read", "estimate", "control", "safety", "write", "publish"}
    assert isinstance(summary["overruns"], int)
    assert all({"t", "kind", "detail"} <= set(e) for e in summary["safety_events"])
    assert "walking" not in summary  # no gait on the bench stand


def test_plugins_json_lists_builtins() -> None:
    proc = run_cli("plugins", "--json")
    assert proc.returncode == 0, proc.stderr
    listing = json.loads(proc.stdout)
    names = {p["name"] for p in listing["prosthesis.controllers"]}
    assert {"id_clf_qp", "id_clf_qp_no_sensor", "id_clf_qp_force_estimate", "pd", "ankle_setpoint_pd",
            "zero_torque", "joint_pd"} <= names
    assert {p["name"] for p in listing["prosthesis.devices"]} >= {"elmo_canopen", "insole_udp"}


def test_sim_run_reports_walking(telemetry_name: str) -> None:
    proc = run_cli("run", str(CONFIGS / "sim_rubber_floor.yaml"), "--duration", "4", "--set",
                   f"telemetry.name={telemetry_name}", "--json", timeout=300)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["realtime_paced"] is False  # sim without dashboard runs in lockstep
    assert summary["ticks"] == 4 * 166
    walking = summary["walking"]
    assert walking["steps"] >= 2
    assert set(walking["knee_rmse_rad"]) == {"stance", "swing"}
