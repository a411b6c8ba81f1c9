"""Estimator: insole processing, stance / non-stance base, phase, socket wrench, health."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.config.estimation import EstimationConfig
from framework.estimation import (
    Estimator,
    InsoleProcessor,
    SocketForceEstimator,
    socket_wrench_world,
)
from framework.insole import insole_layout
from framework.model import DeviceModel
from framework.signals import (
    Domain,
    Health,
    ImuSample,
    InsoleFrame,
    JointState,
    SampleMeta,
    SensorFrame,
    Wrench,
)

ROOT = Path(__file__).resolve().parents[2]
GAIT = str(ROOT / "configs/gaits/normative.yaml")


def meta(t: float, seq: int, health: Health = Health.OK) -> SampleMeta:
    return SampleMeta(t, t, seq, health)


def quat_pitch(pitch: float) -> np.ndarray:
    return np.array([np.cos(pitch / 2), 0.0, np.sin(pitch / 2), 0.0])


def frame(t: float, seq: int, device: DeviceSpec, knee: float, ankle: float, kd: float, ad: float,
          cells: np.ndarray | None, pitch: float = 0.0, rate: float = 0.0,
          wrench: tuple[float, float, float] = (0.0, -500.0, 0.0),
          imu_health: Health = Health.OK) -> SensorFrame:
    joints = {"knee": JointState("knee", knee, kd, 0.0, meta(t, seq)),
              "ankle": JointState("ankle", ankle, ad, 0.0, meta(t, seq))}
    ins = None if cells is None else InsoleFrame(cells, 0.0, 0.0, 0.0, 0.0, meta(t, seq))
    imu = ImuSample(quat_pitch(pitch + device.imu.pitch_rad), np.array([0.0, rate, 0.0]), np.zeros(3),
                    meta(t, seq, imu_health))
    lc = Wrench(wrench[0], 0.0, wrench[1], 0.0, wrench[2], 0.0, meta(t, seq))
    return SensorFrame(t, joints, lc, ins, imu)


def uniform_cells(device: DeviceSpec, total_n: float) -> np.ndarray:
    layout = insole_layout(device.foot.insole)
    return np.full(layout.n_cells, total_n / (layout.n_cells * layout.cell_area_m2) / 1000.0)


def test_insole_summary_uniform_and_point_loads(device: DeviceSpec) -> None:
    proc = InsoleProcessor(device, sigma_cells=1.0, window=1)
    layout = insole_layout(device.foot.insole)
    cells = uniform_cells(device, 600.0)
    s = proc.update(InsoleFrame(cells, 0, 0, 0, 0, meta(0, 0)))
    assert s.fz_n == pytest.approx(600.0, rel=1e-9)  # smoothing of a uniform map changes nothing
    assert s.cop_x_m == pytest.approx(float(layout.x_m.mean()), abs=1e-9)
    # a single loaded cell: smoothing spreads it but the CoP stays near it
    one = np.zeros(layout.n_cells)
    idx = int(np.argmax(layout.x_m))
    one[idx] = 100.0
    s = proc.update(InsoleFrame(one, 0, 0, 0, 0, meta(0, 1)))
    assert s.cop_x_m == pytest.approx(float(layout.x_m[idx]), abs=2 * layout.pitch_m)
    assert s.my_nm == pytest.approx(s.fz_n * s.cop_x_m)
    assert s.cop_x_m > 0.1


def test_insole_moving_average_over_scans(device: DeviceSpec) -> None:
    proc = InsoleProcessor(device, sigma_cells=0.0, window=3)
    out = [proc.update(InsoleFrame(uniform_cells(device, f), 0, 0, 0, 0, meta(0, i))).fz_n
           for i, f in enumerate([300.0, 600.0, 900.0, 900.0])]
    assert out == pytest.approx([300.0, 450.0, 600.0, 800.0])
    # a repeated sequence number (no new scan) is not averaged in twice
    again = proc.update(InsoleFrame(uniform_cells(device, 0.0), 0, 0, 0, 0, meta(0, 3)))
    assert again.fz_n == pytest.approx(800.0)


def test_socket_force_estimator_window() -> None:
    est = SocketForceEstimator(window=4)
    vals = [est.update(np.array([v, 0.0, 0.0]))[0] for v in (4.0, 0.0, 0.0, 0.0, 0.0)]
    assert vals == pytest.approx([4.0, 2.0, 4 / 3, 1.0, 0.0])


def test_socket_wrench_rotation_and_offset(device: DeviceSpec) -> None:
    w = Wrench(0.0, 0.0, -100.0, 0.0, 0.0, 0.0, meta(0, 0))
    pitched = socket_wrench_world(w, 0.5, device)
    assert pitched[0] == pytest.approx(-100.0 * np.sin(0.5))
    assert pitched[1] == pytest.approx(-100.0 * np.cos(0.5))
    shifted = device.model_copy(update={"load_cell": device.load_cell.model_copy(update={"x_m": 0.1})})
    f = socket_wrench_world(w, 0.0, shifted)
    assert f[2] == pytest.approx(-0.1 * -100.0)  # -r_x f_z


def test_stance_base_from_foot_flat_kinematics(device: DeviceSpec) -> None:
    # the paper's foot-flat inverse kinematics (the frames' IMU pitch 0 is ignored here)
    est = Estimator(device, GAIT, 200.0, EstimationConfig(stance_pitch_source="kinematics"))
    cells = uniform_cells(device, 600.0)
    knee, ankle, kd, ad = 0.2, 0.1, 0.5, -0.3
    st = None
    for i in range(5):
        st = est.update(frame(i * 0.005, i, device, knee, ankle, kd, ad, cells))
    assert st is not None and st.valid and st.domain == Domain.STANCE
    m = DeviceModel(device)
    m.compute(st.q, st.qd)
    assert st.q[2] == pytest.approx(ankle - knee)
    np.testing.assert_allclose(m.J_h @ st.qd, 0.0, atol=1e-12)  # sole at rest
    assert m.pose("sole")[2] == pytest.approx(0.0, abs=1e-12)   # foot flat
    assert m.pose("sole")[1] == pytest.approx(0.0, abs=1e-12)   # on the ground
    assert st.ground[1] == pytest.approx(600.0, rel=1e-6)
    assert np.isnan(st.ground[0])
    assert st.socket_wrench[1] == pytest.approx(-500.0 * np.cos(ankle - knee))
    assert 0.0 <= st.phase <= 1.0


def test_non_stance_uses_imu_and_time_phase(device: DeviceSpec) -> None:
    est = Estimator(device, GAIT, 200.0, EstimationConfig(adapt_swing_duration=False))
    t = 0.0
    for i in range(20):  # stance
        est.update(frame(t, i, device, 0.1, 0.0, 0, 0, uniform_cells(device, 600.0)))
        t += 0.005
    t_off = None
    st = None
    for i in range(20, 60):  # lift-off and swing
        st = est.update(frame(t, i, device, 0.8, -0.1, 2.0, 0.5, np.zeros(101), pitch=-0.3, rate=1.2))
        if t_off is None and st.domain == Domain.NON_STANCE:
            t_off = t
        t += 0.005
    assert st is not None and t_off is not None and st.domain == Domain.NON_STANCE
    assert st.q[2] == pytest.approx(-0.3) and st.qd[2] == pytest.approx(1.2)
    expected = (st.t_s - t_off) / est.gait.phase.non_stance_duration_s  # type: ignore[union-attr]
    assert st.phase == pytest.approx(expected)
    # unhealthy IMU in non-stance: invalid with a reason
    bad = est.update(frame(t, 99, device, 0.8, -0.1, 0, 0, np.zeros(101), imu_health=Health.STALE))
    assert not bad.valid and "imu" in bad.reason


def test_stance_phase_advances_with_the_socket(device: DeviceSpec) -> None:
    est = Estimator(device, GAIT, 200.0, EstimationConfig())
    cells = uniform_cells(device, 600.0)
    phases = []
    for i, thigh_pitch in enumerate(np.linspace(-0.35, 0.2, 12)):  # thigh from flexed to extended
        st = est.update(frame(i * 0.005, i, device, 0.15, 0.05, 0, 0, cells, pitch=thigh_pitch))
        phases.append(st.phase)
    assert np.all(np.diff(phases[1:]) > 0)
    assert phases[1] < 0.2 and phases[-1] > 0.5


def test_missing_sensors_give_invalid_state(device: DeviceSpec) -> None:
    est = Estimator(device, GAIT, 200.0, EstimationConfig())
    joints_missing = SensorFrame(0.0, {}, None, None, None)
    st = est.update(joints_missing)
    assert not st.valid
    assert "joint knee missing" in st.reason and "insole missing" in st.reason
    assert np.all(np.isnan(st.socket_wrench))


def test_estimation_config_rejects_inverted_hysteresis() -> None:
    with pytest.raises(ValueError, match="contact_off_n"):
        EstimationConfig(contact_on_n=30.0, contact_off_n=50.0)


def _walk_contacts(est: Estimator, device: DeviceSpec, pattern: list[tuple[bool, float]],
                   dt: float = 0.005) -> list[tuple[float, Domain, float]]:
    """Feed (in contact, seconds) segments; returns (t, domain, phase) per tick."""
    out = []
    t, seq = 0.0, 0
    for contact, seconds in pattern:
        cells = uniform_cells(device, 600.0) if contact else np.zeros(101)
        for _ in range(round(seconds / dt)):
            st = est.update(frame(t, seq, device, 0.3, 0.0, 0.0, 0.0, cells, pitch=-0.2))
            out.append((t, st.domain, st.phase))
            t += dt
            seq += 1
    return out


def test_scuff_in_swing_does_not_restart_the_swing_clock(device: DeviceSpec) -> None:
    """A 60 ms toe scuff in mid-swing: the swing phase resumes where it was (time since the real
    lift-off), and the next swing is still scaled by the real stance, not by the scuff."""
    est = Estimator(device, GAIT, 200.0, EstimationConfig())
    nominal = est.gait.phase  # type: ignore[union-attr]
    pattern = [(True, 0.8), (False, 0.2), (True, 0.06), (False, 0.1)]
    ticks = _walk_contacts(est, device, pattern)
    lift_off = next(t for t, d, _ in ticks if d == Domain.NON_STANCE)
    t_last, d_last, phase_last = ticks[-1]
    assert d_last == Domain.NON_STANCE
    expected_s = nominal.non_stance_duration_s * (0.8 / nominal.stance_duration_s)
    assert phase_last == pytest.approx((t_last - lift_off) / expected_s, abs=0.02)
    # without the rule the scuff restarts the clock and sets the stance to 60 ms: phase 1 at once
    plain = Estimator(device, GAIT, 200.0, EstimationConfig(scuff_max_fraction=0.0))
    old = _walk_contacts(plain, device, pattern)
    assert old[-1][2] == pytest.approx(1.0)
    assert phase_last < 0.9


def test_real_stance_still_sets_the_swing_duration(device: DeviceSpec) -> None:
    est = Estimator(device, GAIT, 200.0, EstimationConfig())
    nominal = est.gait.phase  # type: ignore[union-attr]
    ticks = _walk_contacts(est, device, [(True, 0.5), (False, 0.6), (True, 0.9), (False, 0.1)])
    second_lift = next(t for t, d, _ in ticks if t > 1.2 and d == Domain.NON_STANCE)
    t_last, _, phase_last = ticks[-1]
    # the 0.9 s stance (well above the scuff limit) scales the next swing
    expected_s = nominal.non_stance_duration_s * (0.9 / nominal.stance_duration_s)
    assert phase_last == pytest.approx((t_last - second_lift) / expected_s, abs=0.02)
