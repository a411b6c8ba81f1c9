"""RES-CLF of the paper (section III-A) for outputs with relative degree two.

Linear output dynamics xi = (y, yd), xi_dot = F xi + G nu. P solves the CARE
F^T P + P F - P G G^T P + Q = 0; P_eps = diag(I/eps, I) P diag(I/eps, I);
V = xi^T P_eps xi; LfV = xi^T (F^T P_eps + P_eps F) xi; LgV = 2 xi^T P_eps G;
Vdot = LfV + LgV nu <= -gamma/eps V. c3 = lambda_min(Q) / lambda_max(P).
The PD gains that make nu_pd = -Kp y - Kd yd the CARE-optimal feedback of the
eps-scaled system are Kp = K_1 / eps^2, Kd = K_2 / eps with K = G^T P.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_continuous_are

from framework.signals import FloatArray


def output_system(n_outputs: int) -> tuple[FloatArray, FloatArray]:
    """(F, G) of n double integrators."""
    n = n_outputs
    f = np.zeros((2 * n, 2 * n))
    f[:n, n:] = np.eye(n)
    g = np.zeros((2 * n, n))
    g[n:, :] = np.eye(n)
    return f, g


def care_residual(p: FloatArray, q: FloatArray, f: FloatArray, g: FloatArray) -> float:
    r = f.T @ p + p @ f - p @ g @ g.T @ p + q
    return float(np.max(np.abs(r)))


@dataclass(frozen=True)
class ResClf:
    """The RES-CLF for ``n`` outputs with weight ``Q`` and rate ``eps``."""

    eps: float
    q: FloatArray
    p: FloatArray
    p_eps: FloatArray
    f: FloatArray
    g: FloatArray
    c3: float
    gamma: float

    @classmethod
    def build(cls, q: FloatArray, eps: float, gamma: float | None = None) -> ResClf:
        q = np.atleast_2d(np.asarray(q, dtype=float))
        if q.shape[0] != q.shape[1] or q.shape[0] % 2:
            raise ValueError(f"Q must be square of even size (2 x outputs), got {q.shape}")
        if not np.allclose(q, q.T) or np.min(np.linalg.eigvalsh(q)) <= 0.0:
            raise ValueError("Q must be symmetric positive definite")
        if not 0.0 < eps < 1.0:
            raise ValueError(f"eps must be in (0, 1), got {eps}")
        n = q.shape[0] // 2
        f, g = output_system(n)
        p = solve_continuous_are(f, g, q, np.eye(n))
        p = 0.5 * (p + p.T)
        scale = np.diag(np.concatenate([np.full(n, 1.0 / eps), np.ones(n)]))
        p_eps = scale @ p @ scale
        c3 = float(np.min(np.linalg.eigvalsh(q)) / np.max(np.linalg.eigvalsh(p)))
        return cls(eps=eps, q=q, p=p, p_eps=p_eps, f=f, g=g, c3=c3,
                   gamma=c3 if gamma is None else float(gamma))

    @property
    def n_outputs(self) -> int:
        return self.g.shape[1]

    def pd_gains(self) -> tuple[FloatArray, FloatArray]:
        """(Kp, Kd) diagonal blocks of the eps-scaled CARE feedback."""
        k = self.g.T @ self.p
        n = self.n_outputs
        return k[:, :n] / self.eps**2, k[:, n:] / self.eps

    def v(self, xi: FloatArray) -> float:
        return float(xi @ self.p_eps @ xi)

    def lf_v(self, xi: FloatArray) -> float:
        return float(xi @ (self.f.T @ self.p_eps + self.p_eps @ self.f) @ xi)

    def lg_v(self, xi: FloatArray) -> FloatArray:
        return np.asarray(2.0 * xi @ self.p_eps @ self.g)

    def vdot(self, xi: FloatArray, nu: FloatArray) -> float:
        return self.lf_v(xi) + float(self.lg_v(xi) @ nu)

    def bound(self, xi: FloatArray) -> float:
        """-gamma/eps V."""
        return -self.gamma / self.eps * self.v(xi)


@dataclass(frozen=True)
class ScalarClf:
    """Plain-float arithmetic of a one-output ResClf for the per-tick path."""

    p11: float
    p12: float
    p22: float
    rate: float  # gamma / eps

    @classmethod
    def of(cls, clf: ResClf) -> ScalarClf:
        if clf.n_outputs != 1:
            raise ValueError("ScalarClf needs a one-output CLF")
        pe = clf.p_eps
        return cls(float(pe[0, 0]), float(pe[0, 1]), float(pe[1, 1]), clf.gamma / clf.eps)

    def terms(self, y: float, yd: float) -> tuple[float, float, float]:
        """(V, LfV, LgV) at xi = (y, yd)."""
        v = self.p11 * y * y + 2.0 * self.p12 * y * yd + self.p22 * yd * yd
        # F^T P + P F with F = [[0, 1], [0, 0]]: [[0, p11], [p11, 2 p12]]
        lf = 2.0 * self.p11 * y * yd + 2.0 * self.p12 * yd * yd
        lg = 2.0 * (self.p12 * y + self.p22 * yd)
        return v, lf, lg
