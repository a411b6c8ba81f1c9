"""QP backends for the ID-CLF-QP: native daqp (default) or any qpsolvers solver.

Problem form: min 1/2 x'Hx + f'x  s.t.  lb <= x <= ub,  A_eq x = b_eq,  a_in x <= b_in.

Two ways to call a backend: :meth:`solve` with any arrays, or - on the per-tick
path - write the problem into the backend's own :attr:`buffers` (for native daqp
these are views into the arrays daqp reads, so nothing is copied) and call
:meth:`solve_buffers`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from framework.signals import FloatArray, QpStatus

INF = 1e30  # daqp treats |bound| >= 1e30 as infinite


@dataclass(frozen=True, slots=True)
class QpBuffers:
    """Constraint arrays a caller fills in place before :meth:`solve_buffers`."""

    lb: FloatArray
    ub: FloatArray
    a_eq: FloatArray
    b_eq: FloatArray
    a_in: FloatArray
    b_in: FloatArray

    @classmethod
    def zeros(cls, n: int, n_eq: int, n_in: int) -> QpBuffers:
        return cls(np.full(n, -INF), np.full(n, INF), np.zeros((n_eq, n)), np.zeros(n_eq),
                   np.zeros((n_in, n)), np.zeros(n_in))


@dataclass(slots=True)
class QpResult:
    x: FloatArray | None
    status: QpStatus
    iterations: int
    solve_time_s: float


class DaqpNative:
    """daqp's own API: bounds first, then the equality and inequality rows."""

    name = "daqp_native"

    @classmethod
    def create(cls, name: str, n: int, n_eq: int, n_in: int, warm_start: bool) -> DaqpNative:
        return cls(n, n_eq, n_in, warm_start)

    def __init__(self, n: int, n_eq: int, n_in: int, warm_start: bool) -> None:
        import daqp

        self._solve = daqp.solve
        self.n, self.n_eq, self.n_in = n, n_eq, n_in
        m = n + n_eq + n_in
        self.A = np.zeros((n_eq + n_in, n))
        self.bu = np.zeros(m)
        self.bl = np.zeros(m)
        self.sense = np.zeros(m, dtype=np.int32)
        self.sense[n:n + n_eq] = 5
        self.bl[:n], self.bu[:n] = -INF, INF
        self.bl[n + n_eq:] = -INF  # one-sided inequality rows
        self.warm_start = warm_start
        # b_eq lives in bu; solve_buffers mirrors it into bl (equality rows need both)
        self.buffers = QpBuffers(self.bl[:n], self.bu[:n], self.A[:n_eq], self.bu[n:n + n_eq],
                                 self.A[n_eq:], self.bu[n + n_eq:])
        self._bl_eq = self.bl[n:n + n_eq]
        self._sense_box = self.sense[:n]
        self._fixed = np.zeros(n, dtype=bool)
        self._five = np.full(n, 5, dtype=np.int32)

    def solve(self, h: FloatArray, f: FloatArray, lb: FloatArray, ub: FloatArray,
              a_eq: FloatArray, b_eq: FloatArray, a_in: FloatArray, b_in: FloatArray,
              x0: FloatArray | None) -> QpResult:
        buf = self.buffers
        for dst, src in ((buf.lb, lb), (buf.ub, ub), (buf.a_eq, a_eq), (buf.b_eq, b_eq),
                         (buf.a_in, a_in), (buf.b_in, b_in)):
            if src is not dst:
                np.copyto(dst, src)
        return self.solve_buffers(h, f, x0)

    def solve_buffers(self, h: FloatArray, f: FloatArray, x0: FloatArray | None) -> QpResult:
        """Solve the problem written into :attr:`buffers`."""
        buf = self.buffers
        self._bl_eq[:] = buf.b_eq
        # fixed variables are equalities (sense 5); bool x int32 avoids a casting loop
        np.equal(buf.lb, buf.ub, self._fixed)
        np.multiply(self._fixed, self._five, self._sense_box)
        t0 = time.perf_counter()
        # Forced equality reduction: with the tiny regularisation the Hessian is nearly
        # singular off the dynamics manifold and daqp's automatic choice then misreports
        # infeasibility in saturated swing states (docs/decisions/control.md).
        if self.warm_start and x0 is not None:
            x, _, flag, info = self._solve(h, f, self.A, self.bu, self.bl, self.sense,
                                           primal_start=x0, eq_reduction=1)
        else:
            x, _, flag, info = self._solve(h, f, self.A, self.bu, self.bl, self.sense, eq_reduction=1)
        dt = time.perf_counter() - t0
        iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        if flag in (1, 2):
            return QpResult(np.asarray(x), QpStatus.SOLVED, iters, dt)
        status = {-1: QpStatus.INFEASIBLE, -4: QpStatus.MAX_ITER}.get(int(flag), QpStatus.FAILED)
        return QpResult(None, status, iters, dt)


class QpSolversBackend:
    """Any solver qpsolvers knows (quadprog, proxqp, osqp, ...)."""

    @classmethod
    def create(cls, name: str, n: int, n_eq: int, n_in: int, warm_start: bool) -> QpSolversBackend:
        backend = cls(name, warm_start)
        backend.buffers = QpBuffers.zeros(n, n_eq, n_in)
        return backend

    def __init__(self, solver: str, warm_start: bool) -> None:
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"QP backend '{solver}' is not installed "
                             f"(available: daqp_native, {', '.join(qpsolvers.available_solvers)})")
        self._qp = qpsolvers
        self.name = solver
        self.buffers: QpBuffers | None = None
        self.warm_start = warm_start
        self.options: dict[str, Any] = {}
        if solver == "proxqp":
            self.options = {"eps_abs": 1e-9, "eps_rel": 0.0}
        elif solver == "osqp":
            self.options = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 100000, "polish": True}

    def solve(self, h: FloatArray, f: FloatArray, lb: FloatArray, ub: FloatArray,
              a_eq: FloatArray, b_eq: FloatArray, a_in: FloatArray, b_in: FloatArray,
              x0: FloatArray | None) -> QpResult:
        # qpsolvers dislikes lb == ub boxes for some backends: move fixed variables to equalities
        fixed = lb == ub
        lb_ = np.where(fixed, -np.inf, np.where(lb <= -INF, -np.inf, lb))
        ub_ = np.where(fixed, np.inf, np.where(ub >= INF, np.inf, ub))
        rows = np.eye(len(lb))[fixed]
        a = np.vstack([a_eq, rows])
        b = np.concatenate([b_eq, lb[fixed]])
        problem = self._qp.Problem(h, f, a_in, b_in, a, b, lb_, ub_)
        t0 = time.perf_counter()
        try:
            sol = self._qp.solve_problem(problem, solver=self.name,
                                         initvals=x0 if self.warm_start else None, **self.options)
        except Exception:  # a backend error is a failed solve, never a torque
            return QpResult(None, QpStatus.FAILED, 0, time.perf_counter() - t0)
        dt = time.perf_counter() - t0
        if not sol.found or sol.x is None or not np.all(np.isfinite(sol.x)):
            return QpResult(None, QpStatus.INFEASIBLE, 0, dt)
        return QpResult(np.asarray(sol.x), QpStatus.SOLVED, 0, dt)


    def solve_buffers(self, h: FloatArray, f: FloatArray, x0: FloatArray | None) -> QpResult:
        """Solve the problem written into :attr:`buffers` (see :func:`make_backend`)."""
        b = self.buffers
        if b is None:
            raise RuntimeError(f"backend '{self.name}' has no buffers: create it with make_backend")
        return self.solve(h, f, b.lb, b.ub, b.a_eq, b.b_eq, b.a_in, b.b_in, x0)


def make_backend(name: str, n: int, n_eq: int, n_in: int,
                 warm_start: bool) -> DaqpNative | QpSolversBackend:
    """The backend registered as ``name`` in the ``prosthesis.qp_backends`` entry points
    (a class with ``create(name, n, n_eq, n_in, warm_start)``), sized for the problem."""
    from framework.registry import QP_BACKENDS, PluginError, default_registry

    try:
        cls = default_registry().load(QP_BACKENDS, name)
    except PluginError as exc:
        raise ValueError(f"QP backend: {exc}") from exc
    backend: DaqpNative | QpSolversBackend = cls.create(name, n, n_eq, n_in, warm_start)
    return backend
