"""knee_ankle_id_clf_qp walks the simulated rubber floor (issue 15 item 2 acceptance).

The real loop in lockstep on the shipped configs/sim_knee_ankle_rubber_floor.yaml (no
dashboard, no recorder process), 40 s of simulated time; every tick record is kept, written
to an MCAP trial record and read back, and the checks run on what was read.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.trial.mcap_io import TrialWriter, read_record

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DURATION_S = 40.0


def run(overrides: list[str], duration_s: float) -> tuple[np.ndarray, list[dict[str, object]], int, float]:
    """configs/sim_knee_ankle_rubber_floor.yaml in lockstep for ``duration_s`` (or to a stop):
    every tick record, the loop's events, its step count and its tick."""
    config = load_config(CONFIGS / "sim_knee_ankle_rubber_floor.yaml", [
        *overrides, "scheduler.realtime=false", "dashboard.enabled=false", "recording.enabled=false"])
    loop = ControlLoop.from_config(config, telemetry=False)
    loop.services.start()
    loop.hal.start()
    ticks: list[np.ndarray] = []
    try:
        for i in range(int(duration_s / loop.dt)):
            keep = loop.tick(i, i * loop.dt, 0.0)
            ticks.append(loop.rec.copy())
            if not keep:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    return np.array(ticks), list(loop.events), loop.walking.steps, loop.dt


@pytest.mark.slow
def test_rubber_floor_40_s_walks_with_heel_flat_toe(tmp_path: Path) -> None:
    ticks, events, steps, dt = run([], DURATION_S)
    # the trial record: the ticks written to a real MCAP file and read back
    writer = TrialWriter(tmp_path / "trial.mcap")
    writer.write_ticks(ticks)
    writer.finish()
    record = read_record(tmp_path / "trial.mcap").ticks
    sub = [int(v) for v in record["contact_domain"]]
    # the same sub-domains read with the mcap library itself: channel /gait, JSON messages
    with (tmp_path / "trial.mcap").open("rb") as f:
        gait = [json.loads(message.data)["contact_domain"]
                for _, channel, message in make_reader(f).iter_messages(topics=["/gait"])
                if channel.message_encoding == "json"]
    assert gait == sub and {1, 2, 3} <= set(gait)
    fallback = record["fallback_active"].max(axis=1)  # either slot on its fallback
    falls = [e for e in events if e["kind"] == "fall"]
    assert not falls, falls
    assert len(sub) == int(DURATION_S / dt)  # ran the whole 40 s
    assert steps >= 30
    # every stance sub-domain is in the record, each in many stances
    runs = [d for i, d in enumerate(sub) if i == 0 or d != sub[i - 1]]
    counts = {d: runs.count(d) for d in (1, 2, 3)}
    assert min(counts.values()) >= 10, counts
    # the hybrid domains of each stance: forward only (heel -> flat -> toe), each at most
    # once, none re-entered; the heel-first stances roll through all three
    stances = [s for s in "".join(map(str, runs)).split("0") if s]  # 0 = non-stance separates them
    assert len(stances) >= 27
    for s in stances:
        assert list(s) == sorted(set(s)), s
    rolled = [s for s in stances if s == "123"]
    # seed 1: 11 full rolls on the pinned numerics (framework/_numerics.py; 15 on the AVX-512
    # machine's bits before session 23): the count of a chaotic walk, bounded below with room
    assert len(rolled) >= 8, stances
    # the two-joint QP is in control almost all the time (its fallback pair < 1 % of ticks)
    assert np.mean(fallback) < 0.01
    # it plans within the safety layer's limits: no safety action in the 40 s (seed 1;
    # docs/decisions/knee-ankle.md, "Third session")
    actions = [e for e in events if e["kind"] in ("joint_limit", "rate_limited", "torque_saturated")]
    assert actions == []
