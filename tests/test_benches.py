"""Benches that cannot rot: every ``bench/*.py`` runs in ``--quick`` mode in a subprocess,
exits 0 and prints exactly one JSON object carrying its key fields.

Only the contract is checked, never a speed: the numbers are the bench's to report (a
loaded machine changes them, not whether the bench works). ``--quick`` is meant to take at
most 15 s; the timeout here only bounds a hang.
"""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import pytest

from tests.conftest import REPO

BENCH = REPO / "bench"
HANG_TIMEOUT_S = 180.0

#: bench -> fields its JSON object must have (dotted for nested objects)
KEY_FIELDS: dict[str, tuple[str, ...]] = {
    "controller_ab": ("bit_identical", "estimator.mismatching_ticks", "IdClfQp.max_abs_torque_diff_nm",
                      "IdClfQp.qp_status_equal", "backend_modules"),
    "controller_tick": ("controller_update_us.p50", "controller_update_us.p99", "floor_us.p99",
                        "ratio_p99", "backends.daqp_native", "ticks", "failed_updates"),
    "dashboard_load": ("phases", "baseline_lateness_p99_us", "loaded_lateness_p99_us",
                       "tick_to_client_p95_ms", "dashboard_loop_rate_hz_p50", "loop_rate_hz"),
    "estop_latency": ("p99_ms.idle", "p99_ms.flooded", "baseline_p99_ms.idle", "period_ms", "target_ms",
                      "refused.flooded", "flood_sent"),
    "hal_latency": ("bench", "rate_hz", "health_at_end"),
    "model_check": ("bench", "duration_s", "cases.rubber_sensed.stance.ticks",
                    "cases.rubber_sensed.knee_rmse_rad.stance", "cases.rubber_sensed.safety_actions"),
    "loop_jitter": ("machine_floor.lateness_us.p99", "idle.lateness_us.p99", "idle.rate_hz",
                    "with_reader.reader.read", "p99_ratio_reader_vs_idle"),
    "sim_speed": ("real_time_factor", "cpu_real_time_factor", "plant_step_us.p50",
                  "baseline_aba_us.p50", "trial.share"),
    "tick_profile": ("stages_us.read.p99", "stages_us.publish.p50", "tick_us.p99", "world_us.p50",
                     "plant_step_us.p50", "baseline_aba_us.p50", "plant_step_over_aba",
                     "profile.top_tottime", "profile.top_cumtime"),
    "trial_recorder": ("ring_publish_read_us_per_tick", "mcap_write_us_per_tick", "read_back_ok",
                       "crash.horizon_ms_max", "crash.flush_interval_ms"),
}


def _has_quick(name: str) -> bool:
    return "--quick" in (BENCH / f"{name}.py").read_text()


def _cases() -> list[Any]:
    cases = []
    for name in sorted(KEY_FIELDS):
        marks = []
        cases.append(pytest.param(name, marks=marks, id=name))
    return cases


def _field(obj: dict[str, Any], dotted: str) -> Any:
    value: Any = obj
    for part in dotted.split("."):
        assert isinstance(value, dict) and part in value, f"missing field {dotted!r}"
        value = value[part]
    return value


def test_every_bench_is_listed() -> None:
    assert {p.stem for p in BENCH.glob("*.py")} == set(KEY_FIELDS)


@pytest.mark.parametrize("name", _cases())
def test_bench_quick_prints_one_json_object(name: str) -> None:
    proc = subprocess.run([sys.executable, str(BENCH / f"{name}.py"), "--quick"], cwd=REPO,
                          capture_output=True, text=True, timeout=HANG_TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-4000:]
    result = json.loads(proc.stdout)  # the whole of stdout: one object, nothing else
    assert isinstance(result, dict)
    for dotted in KEY_FIELDS[name]:
        _field(result, dotted)
    if name == "trial_recorder":
        assert result["read_back_ok"] is True
        assert result["crash"]["runs"][0]["ticks_on_disk"] > 0
    elif name == "loop_jitter":
        assert result["idle"]["ticks"] == result["with_reader"]["ticks"] == 1000  # 1 s at 1 kHz
    elif name == "tick_profile":
        assert result["ticks"] == 1500  # 1.5 s at 1 kHz
        assert result["profile"]["top_tottime"] and result["profile"]["top_cumtime"]
    elif name == "controller_tick":
        assert result["failed_updates"] == 0

