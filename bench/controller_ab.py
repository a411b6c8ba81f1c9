"""In-process A/B of the controller's per-tick code: a base commit against the working tree.

Records the estimator's and the knee controller's inputs over a lockstep trial of
``configs/sim_rubber_floor.yaml`` (force-sensing ID-CLF-QP at 166 Hz, telemetry off), then
replays them into the base commit's code and into the working tree's, tick by tick in
alternating order, and compares every output field as bits (NaN-aware): the estimator's
state, and the ``ControllerOutput`` of all three ID-CLF-QP variants (the no-sensor and the
force-estimating variants replay the force-sensing trial's inputs). Timing fields
(``solve_time_s``) are not compared. The base code is the commit's own
``framework/{model,estimation,clf,_estimation_kernel}.py`` and
``plugins/{qp_backends,id_clf_qp,_kernels}.py`` loaded under another package name (the kernels
compiled from the base's source); everything else is shared.

The replayed controllers get the run's joint limits, so the recorded ``applied_nm`` sets
their slew window as in the loop. A second section, ``compiled_vs_numpy``, replays the same
inputs into the working tree's controller with the compiled tick (``kernel: true``, the
default) and without it (``kernel: false``), and the estimator with and without the compiled
insole scan: the same comparison, within one tree.

Usage: python bench/controller_ab.py [--base COMMIT] [--ticks 2000] [--seed N] [--quick]
Prints one JSON object: mismatching ticks per output (0 = bit-identical), the largest
torque difference, QP status agreement, and the per-call times of both (p50 / p99, us).
"""

from __future__ import annotations

import argparse
import copy
import importlib
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from framework.config.loader import load_config  # noqa: E402
from framework.controller import ControlInputs, ControllerContext  # noqa: E402
from framework.limits import joint_limits  # noqa: E402
from framework.loop import ControlLoop  # noqa: E402
from framework.signals import ControllerOutput, EstimatedState, SensorFrame  # noqa: E402

CONFIG = ROOT / "configs" / "sim_rubber_floor.yaml"
#: the files whose base version is loaded, and the module names their imports use
SWAPPED = {"framework/model.py": "framework.model", "framework/estimation.py": "framework.estimation",
           "framework/clf.py": "framework.clf", "plugins/qp_backends.py": "plugins.qp_backends",
           "plugins/id_clf_qp.py": "plugins.id_clf_qp",
           # the compiled kernels too (numba compiles the base's copies in the temporary directory)
           "framework/_estimation_kernel.py": "framework._estimation_kernel",
           "plugins/_kernels.py": "plugins._kernels"}
VARIANTS = ("IdClfQp", "IdClfQpNoSensor", "IdClfQpForceEstimate")
TIMING = {"solve_time_s"}


def load_base(commit: str, into: Path) -> dict[str, Any]:
    """The base commit's versions of SWAPPED as modules of a package ``_ab_base``."""
    pkg = into / "_ab_base"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for path in SWAPPED:
        found = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{path}"], capture_output=True, text=True)
        if found.returncode != 0:  # not in the base commit (a kernel file added later): skipped
            continue
        text = found.stdout
        for other in SWAPPED.values():
            pkg_name, name = other.rsplit(".", 1)
            text = text.replace(f"from {other} import", f"from _ab_base.{name} import")
            text = text.replace(f"from {pkg_name} import {name}", f"from _ab_base import {name}")
        (pkg / Path(path).name).write_text(text)
    sys.path.insert(0, str(into))
    mods = {m.rsplit(".", 1)[1]: importlib.import_module(f"_ab_base.{m.rsplit('.', 1)[1]}")
            for m in SWAPPED.values() if (pkg / f"{m.rsplit('.', 1)[1]}.py").exists()}
    # make_backend resolves the registry's entry points, which name the working tree's
    # module: the base controller gets the base module's backend classes instead
    backends = mods["qp_backends"]

    def base_backend(name: str, n: int, n_eq: int, n_in: int, warm_start: bool) -> Any:
        cls = backends.DaqpNative if name == "daqp_native" else backends.QpSolversBackend
        return cls.create(name, n, n_eq, n_in, warm_start)

    mods["id_clf_qp"].make_backend = base_backend
    return mods


def _copy_inputs(inp: ControlInputs) -> ControlInputs:
    """A deep copy; ``applied_nm`` is the loop's read-only view (not copyable): its values."""
    return ControlInputs(inp.t_s, inp.dt_s, copy.deepcopy(inp.state), copy.deepcopy(inp.sensors),
                         dict(inp.known_torques_nm), dict(inp.applied_nm))


def record(ticks: int, seed: int | None) -> tuple[Any, list[SensorFrame], list[ControlInputs]]:
    """(config, the estimator's frames, the knee QP's inputs) of a lockstep trial."""
    import plugins.id_clf_qp as qp

    overrides = [f"duration_s={ticks / 166.0 + 1.0}", "scheduler.realtime=false"]
    config = load_config(CONFIG, overrides + ([] if seed is None else [f"sim.seed={seed}"]))
    loop = ControlLoop.from_config(config, telemetry=False)
    frames: list[SensorFrame] = []
    inputs: list[ControlInputs] = []
    real_update = qp.IdClfQp.update
    real_est = type(loop.estimator).update

    def rec_update(self: Any, inp: ControlInputs) -> ControllerOutput:
        if type(self) is qp.IdClfQp and self.slot == "knee":
            inputs.append(_copy_inputs(inp))
        return real_update(self, inp)

    def rec_est(self: Any, frame: SensorFrame) -> EstimatedState:
        frames.append(copy.deepcopy(frame))
        return real_est(self, frame)

    qp.IdClfQp.update = rec_update  # type: ignore[method-assign]
    type(loop.estimator).update = rec_est  # type: ignore[method-assign]
    loop.services.start()
    loop.hal.start()
    try:
        i = 0
        while len(inputs) < ticks and loop.tick(i, i * loop.dt, 0.0):
            i += 1
    finally:
        qp.IdClfQp.update = real_update  # type: ignore[method-assign]
        type(loop.estimator).update = real_est  # type: ignore[method-assign]
        loop.hal.stop()
        loop.services.stop()
    return config, frames, inputs


def bits(value: Any) -> Any:
    """A comparable form in which equal bits compare equal (NaN included, -0.0 != 0.0)."""
    if isinstance(value, np.ndarray):
        return (value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, float):
        return ("f", np.float64(value).tobytes())
    if isinstance(value, dict):
        return tuple(sorted((k, bits(v)) for k, v in value.items()))
    return value


def fields_of(obj: Any) -> dict[str, Any]:
    return {name: getattr(obj, name) for name in obj.__slots__}


def pct(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values) * 1e6
    return {"p50": round(float(np.percentile(arr, 50)), 2), "p99": round(float(np.percentile(arr, 99)), 2)}


def compare(outs_a: list[Any], outs_b: list[Any]) -> dict[str, Any]:
    mismatch: dict[str, int] = {}
    for a, b in zip(outs_a, outs_b, strict=True):
        fa, fb = fields_of(a), fields_of(b)
        for name in fa:
            if name not in TIMING and bits(fa[name]) != bits(fb[name]):
                mismatch[name] = mismatch.get(name, 0) + 1
    return mismatch


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--base", default=None, help="commit of the old code (default: the merge base "
                        "of HEAD and main)")
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=None, help="sim.seed (default: the config's)")
    parser.add_argument("--quick", action="store_true", help="300 ticks")
    args = parser.parse_args()
    if args.quick:
        args.ticks = min(args.ticks, 300)
    git = ["git", "-C", str(ROOT)]
    base = args.base
    if base is None:  # the merge base with main; HEAD where there is none (a clone of main alone)
        found = subprocess.run([*git, "merge-base", "HEAD", "main"], capture_output=True, text=True)
        base = found.stdout.strip() if found.returncode == 0 else "HEAD"
    base_commit = subprocess.run([*git, "rev-parse", base], check=True, capture_output=True,
                                 text=True).stdout.strip()
    config, frames, inputs = record(args.ticks, args.seed)
    import framework.estimation as new_est
    import plugins.id_clf_qp as new_qp

    with tempfile.TemporaryDirectory() as tmp:
        old = load_base(base_commit, Path(tmp))
        device, gait, rate = config.device, config.gait, config.scheduler.rate_hz
        limits = joint_limits(config.safety, device, ("knee", "ankle"), rate)
        context = ControllerContext("knee", rate, device, config.subject, gait, estimation=config.estimation,
                                    limits=limits)
        result: dict[str, Any] = {"bench": "controller_ab", "base": base_commit[:10], "ticks": len(inputs),
                                  "frames": len(frames), "seed": config.sim.seed}
        # the estimator
        ests = [mod.Estimator(device, gait, rate, config.estimation)
                for mod in (old["estimation"], new_est)]
        outs: list[list[Any]] = [[], []]
        times: list[list[float]] = [[], []]
        pc = time.perf_counter
        for i, frame in enumerate(frames):
            for k in ((0, 1) if i % 2 == 0 else (1, 0)):
                t0 = pc()
                out = ests[k].update(frame)
                times[k].append(pc() - t0)
                outs[k].append(out)
        result["estimator"] = {"mismatching_ticks": compare(outs[0], outs[1]),
                               "old_us": pct(times[0]), "new_us": pct(times[1])}
        # the three controllers
        for name in VARIANTS:
            ctrls = []
            for mod in (old["id_clf_qp"], new_qp):
                ctrl = getattr(mod, name).from_params({}, "knee")
                ctrl.configure(context)
                ctrl.activate(inputs[0].state)
                ctrls.append(ctrl)
            result.setdefault("backend_modules", [type(c.backend).__module__ for c in ctrls])
            outs, times = [[], []], [[], []]
            for i, inp in enumerate(inputs):
                for k in ((0, 1) if i % 2 == 0 else (1, 0)):
                    t0 = pc()
                    out = ctrls[k].update(inp)
                    times[k].append(pc() - t0)
                    outs[k].append(out)
            du = [abs(a.torque_nm["knee"] - b.torque_nm["knee"]) for a, b in zip(outs[0], outs[1], strict=True)
                  if math.isfinite(a.torque_nm["knee"]) and math.isfinite(b.torque_nm["knee"])]
            result[name] = {
                "mismatching_ticks": compare(outs[0], outs[1]),
                "max_abs_torque_diff_nm": max(du) if du else 0.0,
                "qp_status_equal": all(a.qp_status == b.qp_status for a, b in zip(outs[0], outs[1], strict=True)),
                "solved": sum(o.ok for o in outs[1]),
                "old_us": pct(times[0]), "new_us": pct(times[1]),
                "ratio_p50": round(float(np.median(times[0]) / np.median(times[1])), 3),
            }
        result["compiled_vs_numpy"] = compiled_vs_numpy(new_est, new_qp, config, context, frames, inputs)
    result["bit_identical"] = not result["estimator"]["mismatching_ticks"] and all(
        not result[name]["mismatching_ticks"] for name in VARIANTS)
    print(json.dumps(result))


def alternate(calls: list[Any], items: list[Any]) -> tuple[list[list[Any]], list[list[float]]]:
    """Each item into each call, in alternating order; (outputs, times) per call."""
    outs: list[list[Any]] = [[], []]
    times: list[list[float]] = [[], []]
    pc = time.perf_counter
    for i, item in enumerate(items):
        for k in ((0, 1) if i % 2 == 0 else (1, 0)):
            t0 = pc()
            out = calls[k](item)
            times[k].append(pc() - t0)
            outs[k].append(out)
    return outs, times


def compiled_vs_numpy(est_mod: Any, qp_mod: Any, config: Any, context: ControllerContext,
                      frames: list[SensorFrame], inputs: list[ControlInputs]) -> dict[str, Any]:
    """The working tree with its compiled parts (index 0) against the same tree without."""
    ests = [est_mod.Estimator(context.device, context.gait_file, context.rate_hz, config.estimation)
            for _ in range(2)]
    ests[1].insole.compiled = False
    if hasattr(ests[1], "compiled"):  # the estimator's compiled tick (third step)
        ests[1].compiled = False
    outs, times = alternate([e.update for e in ests], frames)
    result: dict[str, Any] = {"estimator": {"compiled_scan": ests[0].insole.compiled,
                                            "compiled_tick": bool(getattr(ests[0], "compiled", False)),
                                            "mismatching_ticks": compare(outs[0], outs[1]),
                                            "compiled_us": pct(times[0]), "numpy_us": pct(times[1])}}
    for name in VARIANTS:
        ctrls = []
        for kernel in (True, False):
            ctrl = getattr(qp_mod, name).from_params({"kernel": kernel}, "knee")
            ctrl.configure(context)
            ctrl.activate(inputs[0].state)
            ctrls.append(ctrl)
        outs, times = alternate([c.update for c in ctrls], inputs)
        result[name] = {"compiled_tick": ctrls[0]._fused,
                        "output_in_tick": bool(getattr(ctrls[0], "_fused_output", False)),
                        "mismatching_ticks": compare(outs[0], outs[1]),
                        "qp_status_equal": all(a.qp_status == b.qp_status for a, b in zip(*outs, strict=True)),
                        "solved": sum(o.ok for o in outs[0]),
                        "compiled_us": pct(times[0]), "numpy_us": pct(times[1]),
                        "ratio_p50": round(float(np.median(times[1]) / np.median(times[0])), 3)}
    result["bit_identical"] = all(not result[k]["mismatching_ticks"] for k in ("estimator", *VARIANTS))
    return result


if __name__ == "__main__":
    main()
