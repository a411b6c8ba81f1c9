"""QP backends for the ID-CLF-QP: native daqp (default) or any qpsolvers solver.

Problem form: min 1/2 x'Hx + f'x  s.t.  lb <= x <= ub,  A_eq x = b_eq,  a_in x <= b_in.

Two ways to call a backend: :meth:`solve` with any arrays, or - on the per-tick
path - write the problem into the backend's own :attr:`buffers` (for native daqp
these are views into the arrays daqp reads, so nothing is copied) and call
:meth:`solve_buffers`.

Native daqp's cold solves call daqp's C entry point ``daqp_quadprog`` directly (through
ctypes, on structs built once that point at the backend's arrays): the same function
``daqp.solve`` calls, on the same data, without the wrapper's per-call argument parsing
and allocations (docs/decisions/performance.md, "Controller").
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from importlib import metadata
from time import perf_counter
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


_SOLVED = QpStatus.SOLVED
#: daqp's exit flags that are not a solution (1, 2) nor a plain failure
_FLAG_STATUS = {-1: QpStatus.INFEASIBLE, -4: QpStatus.MAX_ITER}

#: daqp versions whose C structs (types.h, api.h) the ctypes layout below was written for
_DAQP_C_LAYOUTS = ("0.11.0",)


#: daqp.solve's keyword defaults (daqp 0.11.0 constants.h, DAQP_DEFAULT_*), eq_reduction aside
_DAQP_DEFAULTS: dict[str, float] = {
    "primal_tol": 1e-6, "dual_tol": 1e-12, "zero_tol": 1e-11, "pivot_tol": 1e-8, "progress_tol": 1e-14,
    "cycle_tol": 10, "iter_limit": 10000, "fval_bound": 1e30, "eps_prox": -1e-6, "eta_prox": -1.0,
    "rho_soft": 1e-6, "rel_subopt": 0.0, "abs_subopt": 0.0, "sing_tol": 3.7e-11, "refactor_tol": 1e-9,
    "time_limit": 0.0, "w_soft": 0.0, "presolve": 1}


class _DaqpProblem(ctypes.Structure):
    _fields_ = [("n", ctypes.c_int), ("m", ctypes.c_int), ("ms", ctypes.c_int),
                ("H", ctypes.c_void_p), ("f", ctypes.c_void_p), ("A", ctypes.c_void_p),
                ("bupper", ctypes.c_void_p), ("blower", ctypes.c_void_p), ("sense", ctypes.c_void_p),
                ("break_points", ctypes.c_void_p), ("nh", ctypes.c_int), ("problem_type", ctypes.c_int)]


class _DaqpSettings(ctypes.Structure):
    _fields_ = [*((name, ctypes.c_double) for name in ("primal_tol", "dual_tol", "zero_tol", "pivot_tol",
                                                       "progress_tol")),
                ("cycle_tol", ctypes.c_int), ("iter_limit", ctypes.c_int),
                *((name, ctypes.c_double) for name in ("fval_bound", "eps_prox", "eta_prox", "rho_soft",
                                                       "rel_subopt", "abs_subopt", "sing_tol", "refactor_tol",
                                                       "time_limit", "w_soft")),
                ("eq_reduction", ctypes.c_int), ("presolve", ctypes.c_int)]


class _DaqpResult(ctypes.Structure):
    _fields_ = [("x", ctypes.c_void_p), ("lam", ctypes.c_void_p), ("fval", ctypes.c_double),
                ("soft_slack", ctypes.c_double), ("exitflag", ctypes.c_int), ("iter", ctypes.c_int),
                ("nodes", ctypes.c_int), ("solve_time", ctypes.c_double), ("setup_time", ctypes.c_double)]


class DaqpC:
    """``daqp_quadprog`` on fixed arrays: structs built once, one foreign call per solve.

    Settings are daqp's defaults (``daqp.solve``'s keyword defaults) with forced equality
    reduction. Only used when the installed daqp is a version whose layout this mirrors
    and a probe solve gives the Python wrapper's result bit for bit (:meth:`load`)."""

    def __init__(self, quadprog: Any, a: FloatArray, bu: FloatArray, bl: FloatArray,
                 sense: np.ndarray, n: int) -> None:
        self._quadprog = quadprog
        m = bu.size
        self.x = np.zeros(n)
        self.lam = np.zeros(m)
        self._keep: tuple[Any, ...] = (a, bu, bl, sense)
        self._h: FloatArray | None = None
        self._f: FloatArray | None = None
        self.problem = _DaqpProblem(n, m, n, None, None, a.ctypes.data, bu.ctypes.data, bl.ctypes.data,
                                    sense.ctypes.data, None, 0, 0)
        self.settings = _DaqpSettings(**_DAQP_DEFAULTS, eq_reduction=1)
        self.result = _DaqpResult(self.x.ctypes.data, self.lam.ctypes.data, 0.0, 0.0, 0, 0, 0, 0.0, 0.0)
        self._args = (ctypes.byref(self.result), ctypes.byref(self.problem), ctypes.byref(self.settings))

    @classmethod
    def load(cls, a: FloatArray, bu: FloatArray, bl: FloatArray, sense: np.ndarray, n: int) -> DaqpC | None:
        import daqp

        try:
            if metadata.version("daqp") not in _DAQP_C_LAYOUTS:
                return None
            quadprog = ctypes.CDLL(daqp.__file__).daqp_quadprog
            quadprog.restype = None
            # argtypes left unset (this CDLL's own function object): the three arguments are
            # always the byref() objects built in __init__, passed as the pointers they are,
            # and ctypes then skips a per-call conversion of each (~0.2-0.3 us a solve)
            fast = cls(quadprog, a, bu, bl, sense, n)
        except (OSError, AttributeError, TypeError, ValueError, KeyError, metadata.PackageNotFoundError):
            return None
        return fast if fast._probe() else None

    def _probe(self) -> bool:
        """A small QP with bounds, an equality and an inequality row, solved both ways."""
        import daqp

        n, a, bu, bl, sense = self.x.size, *self._keep
        saved = [arr.copy() for arr in (a, bu, bl, sense)]
        rng = np.random.default_rng(0)
        m = rng.normal(size=(n, n))
        h = m @ m.T + np.eye(n)
        f = rng.normal(size=n)
        a[:] = rng.normal(size=a.shape)
        bu[:], bl[:] = 1.0, -1.0
        sense[:] = 0
        if a.shape[0]:
            sense[n] = 5
            bl[n] = bu[n] = 0.25
        try:
            x0, fval0, flag0, info0 = daqp.solve(h, f, a, bu, bl, sense, eq_reduction=1)
            flag, iters = self.solve(h, f)
            return bool(flag == flag0 and iters == info0["iterations"] and self.result.fval == fval0
                        and np.array_equal(self.x, x0) and np.array_equal(self.lam, info0["lam"]))
        finally:
            for arr, old in zip((a, bu, bl, sense), saved, strict=True):
                arr[...] = old
            self._h = self._f = None

    def point_at(self, h: FloatArray, f: FloatArray, a: FloatArray, bu: FloatArray, bl: FloatArray,
                 sense: np.ndarray) -> None:
        """Point the problem at other arrays of the same sizes (C-contiguous float64, int32
        sense; kept alive here): for benchmarks that solve captured problems in place."""
        n, m = self.x.size, self.lam.size
        if (h.shape != (n, n) or f.shape != (n,) or a.shape != (m - n, n) or bu.shape != (m,)
                or bl.shape != (m,) or sense.shape != (m,)):
            raise ValueError("problem sizes differ from the ones this solver was built for")
        if not (all(x.flags.c_contiguous and x.dtype == np.float64 for x in (h, f, a, bu, bl))
                and sense.flags.c_contiguous and sense.dtype == np.intc):
            raise ValueError("point_at needs C-contiguous float64 arrays and an int32 sense")
        self._keep = (a, bu, bl, sense)
        self._h, self._f = h, f
        p = self.problem
        p.H, p.f, p.A = h.ctypes.data, f.ctypes.data, a.ctypes.data
        p.bupper, p.blower, p.sense = bu.ctypes.data, bl.ctypes.data, sense.ctypes.data

    def use(self, h: FloatArray, f: FloatArray) -> None:
        """Point the problem's H and f at these arrays (copied first unless C-contiguous
        float64; kept alive here): what :meth:`solve` does when they are not the last ones."""
        n = self.x.size
        if h.shape != (n, n) or f.shape != (n,):
            raise ValueError(f"QP of {n} variables needs H ({n}, {n}) and f ({n},), "
                             f"got {h.shape} and {f.shape}")
        if not (h.flags.c_contiguous and f.flags.c_contiguous and h.dtype == f.dtype == np.float64):
            h, f = np.ascontiguousarray(h, dtype=np.float64), np.ascontiguousarray(f, dtype=np.float64)
        self._h, self._f = h, f
        self.problem.H, self.problem.f = h.ctypes.data, f.ctypes.data

    def solve(self, h: FloatArray, f: FloatArray) -> tuple[int, int]:
        """(exitflag, iterations); the solution is in :attr:`x`."""
        if h is not self._h or f is not self._f:
            self.use(h, f)
        self._quadprog(*self._args)
        res = self.result
        return res.exitflag, res.iter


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
        self._c = DaqpC.load(self.A, self.bu, self.bl, self.sense, n)

    def solve(self, h: FloatArray, f: FloatArray, lb: FloatArray, ub: FloatArray,
              a_eq: FloatArray, b_eq: FloatArray, a_in: FloatArray, b_in: FloatArray,
              x0: FloatArray | None) -> QpResult:
        buf = self.buffers
        for dst, src in ((buf.lb, lb), (buf.ub, ub), (buf.a_eq, a_eq), (buf.b_eq, b_eq),
                         (buf.a_in, a_in), (buf.b_in, b_in)):
            if src is not dst:
                np.copyto(dst, src)
        return self.solve_buffers(h, f, x0)

    @property
    def c_solver(self) -> DaqpC | None:
        """The C entry point's solver, or None when the wrapper is used (see :class:`DaqpC`)."""
        return self._c

    def solve_prepared(self, h: FloatArray, f: FloatArray) -> QpResult:
        """Cold solve by the C entry point of a problem written straight into :attr:`A`,
        :attr:`bu`, :attr:`bl` and :attr:`sense` (b_eq in both bounds, fixed variables with
        sense 5: what :meth:`solve_buffers` adds); needs :attr:`c_solver`."""
        c = self._c
        if c is None:
            raise RuntimeError("solve_prepared needs daqp's C entry point (c_solver is None)")
        # DaqpC.solve written out (one Python call less per tick, ~0.3 us): the same foreign
        # call on the same structs; the clock now starts after the arrays' identity check
        if h is not c._h or f is not c._f:
            c.use(h, f)
        call, args, res = c._quadprog, c._args, c.result
        t0 = perf_counter()
        call(*args)
        dt = perf_counter() - t0
        flag = res.exitflag
        if flag == 1 or flag == 2:
            return QpResult(c.x.copy(), _SOLVED, res.iter, dt)  # a copy: the caller keeps x
        return QpResult(None, _FLAG_STATUS.get(flag, QpStatus.FAILED), res.iter, dt)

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
            dt = time.perf_counter() - t0
            iters = int(info.get("iterations", 0)) if isinstance(info, dict) else 0
        elif self._c is not None:
            flag, iters = self._c.solve(h, f)
            dt = time.perf_counter() - t0
            x = self._c.x.copy()  # the result is kept by the caller: not the solver's buffer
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
