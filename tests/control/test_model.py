"""Device model vs an independent hand-derived planar model, and Jdot terms vs FD."""

from __future__ import annotations

import numpy as np
import pytest

from framework.config.device import DeviceSpec
from framework.model import FRAME_NAMES, DeviceModel, armature

G = 9.81


def _rot(a: float) -> np.ndarray:
    # Planar rotation about +y acting on (x, z): x -> (cos a, -sin a).
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, s], [-s, c]])


def _hand_terms(device: DeviceSpec, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """D and H of the chain socket -> shank -> foot by Lagrange with numeric COM Jacobians.

    Independent of Pinocchio: COM positions are written out by hand and the
    Jacobians / their derivatives are taken analytically through rotation derivatives.
    """
    ls = device.links
    phi, k, a = q[2], q[3], q[4]
    angles = [phi, phi + k, phi + k - a]  # absolute pitch of socket, shank, foot
    # d(angle)/dq rows
    dang = np.array([[0, 0, 1, 0, 0], [0, 0, 1, 1, 0], [0, 0, 1, 1, -1]], dtype=float)
    origins_local = [np.zeros(2), np.array([0.0, -ls.socket.length_m]), np.array([0.0, -ls.shank.length_m])]
    links = [ls.socket, ls.shank, ls.foot]

    def drot(a_: float) -> np.ndarray:
        c, s = np.cos(a_), np.sin(a_)
        return np.array([[-s, c], [-c, -s]])

    def ddrot(a_: float) -> np.ndarray:
        return -_rot(a_)

    D = np.zeros((5, 5))
    H = np.zeros(5)
    # position of link i origin: p_i = base + sum_{j<i} R(angle_{j}) o_{j+1}
    for i, link in enumerate(links):
        com = np.array(link.com_m)
        # terms: (angle index, local vector)
        terms = [(j, origins_local[j + 1]) for j in range(i)] + [(i, com)]
        J = np.zeros((2, 5))
        J[:, 0] = [1, 0]
        J[:, 1] = [0, 1]
        Jdqd = np.zeros(2)
        for j, vec in terms:
            rate = dang[j] @ qd
            J += np.outer(drot(angles[j]) @ vec, dang[j])
            Jdqd += ddrot(angles[j]) @ vec * rate * rate
        Jw = dang[i]
        D += link.mass_kg * J.T @ J + link.inertia_kgm2 * np.outer(Jw, Jw)
        # H = Coriolis + gravity: m J^T (Jdot qd) + m g J_z^T (angular part has no bias: dang const)
        H += link.mass_kg * J.T @ Jdqd + link.mass_kg * G * J[1]
    return D, H


def _random_states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.8, 0.8),
                      rng.uniform(0, 1.5), rng.uniform(-0.4, 0.3)])
        qd = rng.uniform(-5, 5, 5)
        out.append((q, qd))
    return out


def test_d_h_match_hand_derived_model(model: DeviceModel, device: DeviceSpec) -> None:
    for q, qd in _random_states(20, 1):
        model.compute(q, qd)
        D, H = _hand_terms(device, q, qd)
        np.testing.assert_allclose(model.D, D, atol=1e-9, rtol=0)
        np.testing.assert_allclose(model.H, H, atol=1e-9, rtol=0)
        assert np.allclose(model.D, model.D.T, atol=0)


def test_gravity_only_at_rest_equals_weight(model: DeviceModel, device: DeviceSpec) -> None:
    model.compute(np.zeros(5), np.zeros(5))
    assert model.H[1] == pytest.approx(device.total_mass_kg * G, abs=1e-9)
    assert model.H[0] == pytest.approx(0.0, abs=1e-12)


def test_armature_adds_reflected_inertia(device: DeviceSpec) -> None:
    plain, geared = DeviceModel(device), DeviceModel(device, include_armature=True)
    q = np.array([0.0, 0.0, 0.1, 0.5, -0.1])
    plain.compute(q, np.zeros(5))
    geared.compute(q, np.zeros(5))
    arm = armature(device)
    assert arm[3] == pytest.approx(1.2e-5 * 120.0**2)
    np.testing.assert_allclose(geared.D - plain.D, np.diag(arm), atol=1e-12)


def _fd_jacobian(model: DeviceModel, frame: str, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.zeros((3, 5))
    for i in range(5):
        dq = np.zeros(5)
        dq[i] = h
        model.forward_kinematics(q + dq)
        p1 = np.array(model.pose(frame))
        model.forward_kinematics(q - dq)
        p0 = np.array(model.pose(frame))
        J[:, i] = (p1 - p0) / (2 * h)
    return J


@pytest.mark.parametrize("frame", FRAME_NAMES)
def test_planar_jacobians_match_fd_of_poses(model: DeviceModel, frame: str) -> None:
    for q, qd in _random_states(5, 2):
        model.compute(q, qd)
        np.testing.assert_allclose(model.frame_jacobian(frame), _fd_jacobian(model, frame, q), atol=1e-7)


def test_jdot_h_qd_matches_fd_of_jacobian(model: DeviceModel) -> None:
    h = 1e-6
    for q, qd in _random_states(10, 3):
        model.compute(q + h * qd, qd)
        j1 = model.J_h.copy()
        model.compute(q - h * qd, qd)
        j0 = model.J_h.copy()
        model.compute(q, qd)
        fd = (j1 - j0) / (2 * h) @ qd
        np.testing.assert_allclose(model.Jdot_h_qd, fd, atol=1e-6)
        assert np.linalg.norm(model.Jdot_h_qd) > 1e-2  # non-trivial states


def test_socket_jacobian_is_the_base(model: DeviceModel) -> None:
    for q, qd in _random_states(3, 4):
        model.compute(q, qd)
        np.testing.assert_allclose(model.J_f, np.eye(3, 5), atol=1e-12)
        np.testing.assert_allclose(model.frame_jdot_qd("socket"), np.zeros(3), atol=1e-12)


def test_frame_geometry_at_zero(model: DeviceModel, device: DeviceSpec) -> None:
    model.compute(np.zeros(5), np.zeros(5))
    ls = device.links
    assert model.pose("knee") == pytest.approx((0.0, -ls.socket.length_m, 0.0))
    ankle_z = -ls.socket.length_m - ls.shank.length_m
    assert model.pose("ankle") == pytest.approx((0.0, ankle_z, 0.0))
    sole_z = ankle_z - device.foot.ankle_height_m
    assert model.pose("sole") == pytest.approx((0.0, sole_z, 0.0))
    assert model.pose("toe") == pytest.approx((device.foot.toe_x_m, sole_z, 0.0))
    assert model.pose("heel") == pytest.approx((device.foot.heel_x_m, sole_z, 0.0))
    assert model.pose("imu") == pytest.approx((device.imu.x_m, device.imu.z_m, device.imu.pitch_rad))


def test_sign_conventions(model: DeviceModel) -> None:
    # Knee flexion swings the ankle backward; dorsiflexion lifts the toe.
    model.forward_kinematics(np.array([0, 0, 0, 0.5, 0.0]))
    assert model.pose("ankle")[0] < -0.1
    model.forward_kinematics(np.array([0, 0, 0, 0.0, 0.3]))
    sole_z = model.pose("sole")[1]
    assert model.pose("toe")[1] > sole_z + 0.03
    assert model.pose("toe")[2] == pytest.approx(-0.3)
