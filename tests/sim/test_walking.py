"""Closed-loop walking in the simulated world (issue 4 acceptance, docs/decisions/walking.md).

Each trial runs the real control loop in lockstep (``ControlLoop.from_config`` on the shipped
``configs/sim_<terrain>.yaml``) and reads the estimate beside the simulator's truth every tick.

Steps are counted as a gait lab does (cadence is steps per minute of both legs): every
prosthesis heel strike after the first is one stride, two steps. 15 strides = 30 steps, about
22 s of walking, which keeps the four terrains within the test budget. Only touchdowns at the
human's own heel strike count (within 0.15 s of its stance starting); a toe scuff in swing,
which the insole guard also sees as a stance domain, is counted apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from framework.config.loader import load_config
from framework.loop import ControlLoop
from framework.signals import Domain

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
STRIDES = 15  # 30 steps
HEEL_STRIKE_S = 0.15


@dataclass
class Trial:
    strides: int   # heel strikes at the human's own stance, one per human stride
    scuffs: int    # touchdowns in the human's swing
    bounces: int   # further touchdowns in the same human stance
    falls: list[str]
    human_strides: int
    pitch_error_rad: dict[int, float]   # 95th percentile |estimated - true| socket pitch per domain
    rate_error_rad_s: dict[int, float]  # the same for the pitch rate
    peak_ground_bw: float
    knee_rmse_rad: dict[int, float]


def walk(terrain: str, strides: int, overrides: list[str] | None = None,
         max_s: float = 40.0) -> Trial:
    config = load_config(CONFIGS / f"sim_{terrain}.yaml", overrides or [])
    loop = ControlLoop.from_config(config, telemetry=False)
    world = loop.services.get("sim").world  # type: ignore[union-attr]
    loop.services.start()
    loop.hal.start()
    rows: list[tuple[float, ...]] = []
    ground: list[float] = []
    strikes = 0
    last = int(Domain.NON_STANCE)
    falls: list[str] = []
    touchdowns: list[int] = []
    human: list[float] = []
    try:
        for i in range(int(max_s / loop.dt)):
            keep = loop.tick(i, i * loop.dt, 0.0)
            rec, truth = loop.rec, world.truth()
            domain = int(rec["domain"])
            if last == int(Domain.NON_STANCE) and domain == int(Domain.STANCE):
                touchdowns.append(i)
            last = domain
            human.append(float(truth["human_stance"]))
            if i % 50 == 0:
                strikes = (_heel_strikes(touchdowns, human, int(HEEL_STRIKE_S / loop.dt))
                           - _bounces(touchdowns, human))
            rows.append((domain, float(rec["q"][2]), float(truth["q"][2]), float(rec["qd"][2]),
                         float(truth["qd"][2]), float(rec["joint_pos_rad"][0]), float(rec["desired_rad"][0])))
            ground.append(float(truth["ground"][1]))
            falls += [e["detail"] for e in loop.events if e["kind"] == "fall"]
            if not keep or falls or strikes > strides:
                break
    finally:
        loop.hal.stop()
        loop.services.stop()
    data = np.array(rows)
    settled = slice(int(3.0 / loop.dt), None)  # after the first two strides
    d, est_p, true_p, est_r, true_r, knee, desired = data[settled].T
    pitch, rate, rmse = {}, {}, {}
    for dom in (int(Domain.STANCE), int(Domain.NON_STANCE)):
        m = d == dom
        pitch[dom] = float(np.percentile(np.abs(est_p[m] - true_p[m]), 95))
        rate[dom] = float(np.percentile(np.abs(est_r[m] - true_r[m]), 95))
        rmse[dom] = float(np.sqrt(np.mean((knee[m] - desired[m]) ** 2)))
    weight = config.subject.mass_kg * 9.81
    strikes = _heel_strikes(touchdowns, human + [0.0] * int(HEEL_STRIKE_S / loop.dt),
                            int(HEEL_STRIKE_S / loop.dt))
    bounces = _bounces(touchdowns, human)
    return Trial(strikes - 1 - bounces, len(touchdowns) - strikes, bounces, falls, world.human.steps(),
                 pitch, rate, float(np.percentile(ground, 99.5)) / weight, rmse)


def _heel_strikes(touchdowns: list[int], human_stance: list[float], window: int) -> int:
    """Touchdowns during the human's stance or within ``window`` ticks before it starts."""
    n = len(human_stance)
    return sum(1 for i in touchdowns
               if i + window < n and max(human_stance[i:i + window + 1]) >= 0.0)


def _bounces(touchdowns: list[int], human_stance: list[float]) -> int:
    """Touchdowns again within the same human stance (the foot came off at loading)."""
    stance = np.asarray(human_stance) >= 0.0
    stance_id = np.cumsum(np.diff(stance.astype(int), prepend=0) == 1)
    ids = [int(stance_id[i]) for i in touchdowns if stance[i]]
    return len(ids) - len(set(ids))


def check_walk(trial: Trial) -> None:
    assert trial.falls == []
    assert trial.strides >= STRIDES, f"{trial.strides} strides"
    # At most one heel strike per human stride (no bounce at loading); toe scuffs in swing
    # stay rare (before the fixes of docs/decisions/walking.md: 2-3 touchdowns per stride).
    assert trial.strides <= trial.human_strides + 1
    assert trial.scuffs <= 0.4 * trial.strides, f"{trial.scuffs} scuffs"
    assert trial.bounces <= 0.3 * trial.strides, f"{trial.bounces} bounces"
    stance, swing = int(Domain.STANCE), int(Domain.NON_STANCE)
    # The estimator's socket pitch and rate follow the truth in both domains (IMU in stance too).
    assert trial.pitch_error_rad[stance] < 0.02 and trial.pitch_error_rad[swing] < 0.02
    assert trial.rate_error_rad_s[stance] < 0.3 and trial.rate_error_rad_s[swing] < 0.3
    # Normal ground forces under the force-sensing knee, heel-strike transients included.
    assert 1.0 < trial.peak_ground_bw < 1.8
    assert trial.knee_rmse_rad[stance] < 0.15
    assert math.isfinite(trial.knee_rmse_rad[swing])


@pytest.mark.slow
@pytest.mark.parametrize("terrain", ["rubber_floor", "track"])
def test_force_sensing_walks_stiff_floors(terrain: str) -> None:
    check_walk(walk(terrain, STRIDES))


@pytest.mark.slow
@pytest.mark.parametrize("terrain", ["grass", "sidewalk"])
def test_force_sensing_walks_grass_and_sidewalk(terrain: str) -> None:
    check_walk(walk(terrain, STRIDES))


@pytest.mark.slow
def test_no_sensor_variant_runs() -> None:
    trial = walk("rubber_floor", 3, ["controllers.knee.type=id_clf_qp_no_sensor"], max_s=6.0)
    assert trial.strides >= 1
    assert all(math.isfinite(v) for v in trial.knee_rmse_rad.values())
