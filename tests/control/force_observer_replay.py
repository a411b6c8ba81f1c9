"""Replay a recorded trial's ticks through :class:`SocketWrenchObserver` and compare
its estimate with the simulator's truth (shared by the test and the diagnosis)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from framework.config.device import DeviceSpec
from framework.estimation import SocketWrenchObserver
from framework.model import DeviceModel
from framework.signals import Domain, EstimatedState, ImuSample, SampleMeta


@dataclass
class ObserverErrors:
    #: stance: RMS error of F_f's knee / ankle torque with the foot on the ground [N m], and the truth's RMS
    stance_joint_rms_nm: tuple[float, float]
    stance_joint_truth_rms_nm: tuple[float, float]
    #: stance: mean estimated and true F_f z [N]
    stance_fz_mean_n: tuple[float, float]
    #: non-stance: RMS error of fx, fz [N]
    swing_force_rms_n: tuple[float, float]
    swing_force_truth_rms_n: tuple[float, float]
    #: non-stance: RMS error of the raw (not averaged) fx, fz against the instantaneous truth [N]
    swing_raw_rms_n: tuple[float, float]


def _moving_average(x: np.ndarray, window: int) -> np.ndarray:
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    i = np.arange(1, len(x) + 1)
    j = np.maximum(0, i - window)
    return np.asarray((c[i] - c[j]) / (i - j)[:, None])


def replay(device: DeviceSpec, ticks: np.ndarray, window: int = 30, skip_s: float = 3.0) -> ObserverErrors:
    model = DeviceModel(device, include_armature=True)
    observer = SocketWrenchObserver(device, window)
    dt = float(np.median(np.diff(ticks["t_s"])))
    est, raw, phis = [], [], []
    for k in range(len(ticks)):
        tk = ticks[k]
        q, qd = tk["q"].astype(float), tk["qd"].astype(float)
        domain = Domain(int(tk["domain"]))
        state = EstimatedState(float(tk["t_s"]), q, qd, domain, float(tk["phase"]), np.zeros(3), np.zeros(3),
                               domain == Domain.STANCE)
        meta = SampleMeta(float(tk["t_s"]), float(tk["t_s"]), k)
        imu = ImuSample(tk["imu_quat_wxyz"].astype(float), tk["imu_gyro_rad_s"].astype(float),
                        tk["imu_accel_m_s2"].astype(float), meta)
        model.compute(q, qd)
        torques = (float(tk["joint_torque_meas_nm"][0]), float(tk["joint_torque_meas_nm"][1]))
        est.append(observer.update(model, state, torques, dt, imu))
        raw.append(observer.raw)
        # F_f's torque on knee and ankle with the foot on the ground: what the QP's
        # contact-constrained dynamics see of the socket load
        phis.append(model.J_h[:, 3:5].T @ np.linalg.inv(model.J_h[:, 0:3].T))
    estimate = np.array(est)
    truth = _moving_average(ticks["true_socket_wrench"].astype(float), window)
    settled = ticks["t_s"] >= ticks["t_s"][0] + skip_s
    stance = (ticks["domain"] == int(Domain.STANCE)) & settled
    swing = (ticks["domain"] == int(Domain.NON_STANCE)) & settled
    phi = np.array(phis)
    je = np.einsum("nij,nj->ni", phi, estimate)[stance]
    jt = np.einsum("nij,nj->ni", phi, truth)[stance]

    def rms(a: np.ndarray) -> tuple[float, float]:
        v = np.sqrt(np.mean(a * a, axis=0))
        return float(v[0]), float(v[1])

    return ObserverErrors(rms(je - jt), rms(jt), (float(estimate[stance, 1].mean()), float(truth[stance, 1].mean())),
                          rms(estimate[swing, 0:2] - truth[swing, 0:2]), rms(truth[swing, 0:2]),
                          rms(np.array(raw)[swing, 0:2] - ticks["true_socket_wrench"][swing, 0:2]))
