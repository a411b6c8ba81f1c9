"""Synthetic but physically plausible gait ticks, published into a real
TelemetryWriter ring (for recorder and report tests that need no simulator).

Also runnable as a producer process (``python -m tests.trials.synthetic NAME``)
for crash tests: it publishes in real time until killed or done.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from framework.config.device import InsoleGeometry
from framework.insole import insole_layout
from framework.telemetry import TICK_DTYPE, TelemetryWriter, empty_tick

REPO = Path(__file__).resolve().parents[2]
GRAVITY = 9.81
STANCE_FRACTION = 0.6


def desired_knee(domain: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Knee flexion (rad): a small stance bump, a large swing flexion."""
    stance = 0.05 + 0.25 * np.sin(np.pi * tau) ** 2
    swing = 0.05 + 1.0 * np.sin(np.pi * tau) ** 2
    return np.where(domain == 0, stance, swing)


def synthetic_ticks(n: int, rate_hz: float = 200.0, seed: int = 0, stance_err_rad: float = 0.03,
                    swing_err_rad: float = 0.02, mass_kg: float = 62.0, stride_s: float = 1.43,
                    sim_truth: bool = True) -> np.ndarray:
    """``n`` consecutive tick records of steady walking (starting in swing)."""
    rng = np.random.default_rng(seed)
    ticks = np.zeros(n, dtype=TICK_DTYPE)
    ticks[:] = empty_tick()
    t = np.arange(n) / rate_hz
    # stride-to-stride variation (cv 2 %), starting mid-swing so the first strike is early
    strides = stride_s * (1.0 + 0.02 * rng.standard_normal(int(t[-1] / stride_s) + 3))
    edges = np.concatenate([[-0.8 * stride_s], -0.8 * stride_s + np.cumsum(strides)])
    k = np.searchsorted(edges, t, side="right") - 1
    c = t - edges[k]
    length = strides[k]
    in_stance = c < STANCE_FRACTION * length
    domain = np.where(in_stance, 0, 1).astype(np.uint8)
    tau = np.where(in_stance, c / (STANCE_FRACTION * length),
                   (c - STANCE_FRACTION * length) / ((1 - STANCE_FRACTION) * length))
    tau = np.clip(tau, 0.0, 1.0)
    desired = desired_knee(domain, tau)
    err_amp = np.where(in_stance, stance_err_rad, swing_err_rad)
    error = err_amp * np.sin(2 * np.pi * tau + 0.3) * math.sqrt(2) + 0.002 * rng.standard_normal(n)
    knee = desired + error
    knee_vel = np.gradient(knee, t)
    ankle = np.where(in_stance, 0.15 * np.sin(np.pi * tau) - 0.05, -0.05)
    torque_knee = np.where(in_stance, -40 * np.sin(np.pi * tau) + 10, 5 * np.sin(2 * np.pi * tau))
    torque_knee = torque_knee + 1.5 * rng.standard_normal(n)
    torque_ankle = np.where(in_stance, -60 * np.sin(np.pi * tau) ** 2, 0.0)

    ticks["seq"] = np.arange(n)
    ticks["t_s"] = t
    ticks["wall_ns"] = time.time_ns() + (t * 1e9).astype(np.int64)
    ticks["domain"] = domain
    ticks["phase"] = tau
    ticks["in_contact"] = in_stance
    ticks["joint_pos_rad"] = np.stack([knee, ankle], axis=1)
    ticks["joint_vel_rad_s"] = np.stack([knee_vel, np.gradient(ankle, t)], axis=1)
    ticks["joint_torque_meas_nm"] = np.stack([torque_knee, torque_ankle], axis=1)
    ticks["desired_rad"] = np.stack([desired, ankle], axis=1)
    ticks["desired_vel_rad_s"] = np.stack([np.gradient(desired, t), np.gradient(ankle, t)], axis=1)
    ticks["torque_ctrl_nm"] = np.stack([torque_knee, torque_ankle], axis=1)
    ticks["torque_cmd_nm"] = np.stack([torque_knee, torque_ankle], axis=1)
    xi2 = error**2 + 0.01 * knee_vel**2 * 0.01
    ticks["clf_v"] = 50 * xi2
    ticks["clf_bound"] = -10 * 50 * xi2
    ticks["clf_vdot"] = -10 * 50 * xi2 + 2.0 * rng.standard_normal(n) * 50 * xi2
    ticks["delta"] = np.abs(rng.standard_normal(n)) * 0.1
    ticks["qp_status"] = 1
    ticks["qp_iterations"] = rng.integers(2, 9, n)
    ticks["solve_us"] = 30 + 5 * rng.random(n)

    fz = np.where(in_stance, mass_kg * GRAVITY * 0.6 * (np.sin(np.pi * tau) ** 0.5), 0.0)
    cop_x = np.where(in_stance, -0.05 + 0.2 * tau, 0.0)
    layout = insole_layout(InsoleGeometry())
    weights = np.exp(-((layout.x_m[None, :] - cop_x[:, None]) ** 2 + layout.y_m[None, :] ** 2)
                     / (2 * 0.03**2))
    weights /= weights.sum(axis=1, keepdims=True)
    ticks["insole_cells_kpa"] = weights * fz[:, None] / layout.cell_area_m2 / 1000.0
    ticks["insole_fz_n"] = fz
    ticks["insole_my_nm"] = fz * cop_x
    ticks["insole_cop_m"] = np.stack([cop_x, np.zeros(n)], axis=1)
    ticks["load_cell"] = np.stack([0.1 * fz, np.zeros(n), -fz - 20, np.zeros(n), 0.05 * fz,
                                   np.zeros(n)], axis=1) + 0.5 * rng.standard_normal((n, 6))
    pitch = 0.3 * np.sin(2 * np.pi * t / stride_s)
    ticks["imu_quat_wxyz"] = np.stack([np.cos(pitch / 2), np.zeros(n), np.sin(pitch / 2),
                                       np.zeros(n)], axis=1)
    ticks["imu_gyro_rad_s"] = np.stack([np.zeros(n), np.gradient(pitch, t), np.zeros(n)], axis=1)
    ticks["imu_accel_m_s2"] = np.stack([np.zeros(n), np.zeros(n), np.full(n, GRAVITY)], axis=1)
    ticks["sensor_seq"] = np.arange(n)[:, None] + np.zeros((1, 4), dtype=np.int64)
    ticks["sensor_t_sample_s"] = t[:, None] - np.array([0.0005, 0.001, 0.005, 0.002])
    ticks["sensor_health"] = 0
    ticks["q"] = np.stack([0.75 * t, 0.9 + 0.02 * np.sin(2 * np.pi * t / stride_s * 2), pitch,
                           knee, ankle], axis=1)
    ticks["qd"] = np.gradient(ticks["q"], t, axis=0)
    ticks["est_ground"] = np.stack([np.full(n, np.nan), fz, fz * cop_x], axis=1)
    ticks["socket_wrench"] = np.stack([0.1 * fz, -fz, 0.05 * fz], axis=1)
    ticks["device_health"][:, :4] = 0
    ticks["device_age_ms"][:, :4] = [0.5, 1.0, 5.0, 2.0]
    ticks["stage_us"] = np.abs(rng.normal([20, 15, 60, 5, 10, 8], [3, 2, 10, 1, 2, 1], (n, 6)))
    ticks["lateness_us"] = np.abs(rng.normal(12, 4, n))
    strikes = np.concatenate([[0], np.cumsum((domain[1:] == 0) & (domain[:-1] == 1))])
    ticks["steps"] = strikes
    if sim_truth:
        ticks["true_q"] = ticks["q"] + 0.001 * rng.standard_normal((n, 5))
        ticks["true_qd"] = ticks["qd"]
        ticks["true_ground"] = np.stack([0.1 * fz, fz, fz * cop_x], axis=1)
        ticks["true_socket_wrench"] = ticks["socket_wrench"]
        ticks["true_cop_x_m"] = cop_x
    return ticks


RING_METADATA = {"slots": ["ankle", "knee"],
                 "controllers": {"ankle": ["ankle_pd", "zero_torque"],
                                 "knee": ["id_clf_qp", "zero_torque"]},
                 "joints": ["knee", "ankle"], "devices": ["knee", "ankle", "load_cell", "insole"],
                 "rate_hz": 200.0, "mode": "sim", "stages": ["read", "estimate", "control",
                                                             "safety", "write", "publish"]}


def publish_realtime(writer: TelemetryWriter, ticks: np.ndarray, rate_hz: float,
                     event_every: int = 0, total: int | None = None) -> None:
    """Publish at the wall clock rate, stamping ``wall_ns`` at publish like the loop.
    With ``total`` beyond ``len(ticks)`` the block repeats (seq and t_s keep counting), so a
    long-lived producer needs no long precomputed trial."""
    start = time.perf_counter()
    rec = empty_tick()
    for i in range(len(ticks) if total is None else total):
        due = start + i / rate_hz
        delay = due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        rec[...] = ticks[i % len(ticks)]
        rec["seq"] = i
        rec["t_s"] = i / rate_hz
        rec["wall_ns"] = time.time_ns()
        writer.ticks.publish(rec)
        if event_every and i % event_every == 0:
            writer.event(float(rec["t_s"]), i, "mark", "operator:test", f"mark {i}",
                         time.time_ns())

def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("name")
    parser.add_argument("--rate", type=float, default=500.0)
    parser.add_argument("--seconds", type=float, default=600.0,
                        help="lifetime; long, so a loaded machine never outlives it in a test")
    args = parser.parse_args()
    n = int(args.seconds * args.rate)
    ticks = synthetic_ticks(min(n, int(10 * args.rate)), args.rate)  # a 10 s block, repeated
    writer = TelemetryWriter(args.name, 1 << 16, {**RING_METADATA, "rate_hz": args.rate})
    print("ready", flush=True)  # the producer protocol of this test helper
    try:
        publish_realtime(writer, ticks, args.rate, event_every=int(args.rate), total=n)
    finally:
        writer.close()


if __name__ == "__main__":
    main()
