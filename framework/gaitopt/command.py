"""``prosthesis gait optimize``: subject file in, optimised gait file and report out.

The gait file has the ``configs/gaits/`` layout (Bezier per domain for the prosthesis knee and
ankle): the stance curves over the forward hip position (``phase.variable: hip_x``, the phase
contract), the non-stance curves over time. The report (``<out>.report.json``) holds the IPOPT
status, the constraint residuals per group, the cost terms, the Bezier fit error and the whole
optimal trajectory. Results are cached by a hash of the inputs and the code.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from framework.config.device import DeviceSpec
from framework.config.errors import ConfigError
from framework.config.loader import data_file_candidates, find_data_file, read_yaml, validate_model
from framework.config.subject import SubjectSpec
from framework.gait import bernstein_basis
from framework.gaitopt.body import COORDINATES, IDX, NQ
from framework.gaitopt.nlp import (
    DOMAINS,
    GaitOptOptions,
    Problem,
    Solution,
    domain_phase,
    fitted_alpha,
    make_problem,
    solution_from_trajectory,
    solve,
)
from framework.gaitopt.nlp import hip_phase as nlp_hip_phase
from framework.signals import FloatArray

#: Gait-file domain of each optimiser domain (the prosthesis' point of view).
GAIT_DOMAIN = {"ps": "stance", "hs": "non_stance"}
JOINTS = {"knee": IDX["prosthesis_knee"], "ankle": IDX["prosthesis_ankle"]}
#: Sources whose change changes the result (the code version of the cache key).
_CODE = (Path(__file__).parent, Path(__file__).parents[1] / "gaitfit.py",
         Path(__file__).parents[1] / "normative.py", Path(__file__).parents[1] / "gait.py")


class GaitOptError(ValueError):
    """The optimiser could not produce a gait (say why)."""


@dataclass(frozen=True)
class Inputs:
    subject_path: Path
    device_path: Path
    terrain_path: Path
    subject: SubjectSpec
    device: DeviceSpec
    friction: float


def _resolve(kind: str, value: str, base: Path, what: str) -> Path:
    found = find_data_file(kind, value, base)
    if found is None:
        looked = ", ".join(str(c) for c in data_file_candidates(kind, value, base))
        raise ConfigError.single(value, what, f"no {what} file named '{value}' (looked at {looked})")
    return found


def load_inputs(subject: str | Path, device: str = "ampro3", terrain: str = "rubber_floor") -> Inputs:
    """Subject (path or name), device and terrain (name or path, resolved from the subject
    file's directory, then configs/). Errors name the file and what is wrong."""
    from hal.sim.terrain import TerrainSpec

    subject_path = _resolve("subjects", str(subject), Path.cwd(), "subject")
    data, lines = read_yaml(subject_path)
    subject_spec = validate_model(SubjectSpec, data, str(subject_path), lines)
    base = subject_path.parent
    device_path = _resolve("devices", device, base, "device")
    data, lines = read_yaml(device_path)
    device_spec = validate_model(DeviceSpec, data, str(device_path), lines)
    terrain_path = _resolve("terrains", terrain, base, "terrain")
    data, lines = read_yaml(terrain_path)
    terrain_spec = validate_model(TerrainSpec, data, str(terrain_path), lines)
    if terrain_spec.slope_deg != 0.0:
        raise ConfigError.single(str(terrain_path), "slope_deg",
                                 "the gait optimiser models level ground only")
    return Inputs(subject_path, device_path, terrain_path, subject_spec, device_spec, terrain_spec.friction)


def code_version() -> str:
    h = hashlib.sha256()
    for root in _CODE:
        for path in sorted(root.glob("*.py")) if root.is_dir() else [root]:
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_key(inputs: Inputs, options: GaitOptOptions, warm_start: Path | None = None) -> str:
    h = hashlib.sha256()
    for path in (inputs.subject_path, inputs.device_path, inputs.terrain_path, *([warm_start] if warm_start else [])):
        h.update(path.read_bytes())
    h.update(json.dumps(options.model_dump(), sort_keys=True).encode())
    h.update(code_version().encode())
    return h.hexdigest()[:24]


def default_cache_dir() -> Path:
    env = os.environ.get("PROSTHESIS_CACHE_DIR")
    if env:
        return Path(env) / "gaitopt"
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "prosthesis-control" / "gaitopt"


def report_path(out: Path) -> Path:
    return out.with_suffix(".report.json")


# --------------------------------------------------------------------------- Bezier fit

def hip_phase(problem: Problem, sol: Solution) -> tuple[FloatArray, FloatArray, float, float]:
    """(tau, dtau/dt, x_start, x_end) of prosthesis stance over the forward hip position."""
    return nlp_hip_phase(problem, sol.q["ps"], sol.qd["ps"])


def socket_over_sole(problem: Problem, sol: Solution) -> tuple[float, float]:
    """Socket x over the prosthesis sole at the start and end of stance (for socket_x readers)."""
    names = problem.dyn.frame_names
    out = []
    for i in (0, -1):
        p = np.array(problem.dyn.points(sol.q["ps"][:, i]))
        out.append(float(p[0, names.index("socket")] - p[0, names.index("prosthesis_sole")]))
    return out[0], out[1]


def contact_drift(problem: Problem, sol: Solution) -> tuple[float, float]:
    """(largest drift of a stance foot (x, z, pitch) from where the domain started, largest
    stance-foot velocity J qd): the contact is imposed on positions, so the velocity measures
    how well the collocated velocities agree with it."""
    drift = speed = 0.0
    for d, side in (("ps", "prosthesis"), ("hs", "human")):
        q, v = sol.q[d], sol.qd[d]
        h0 = np.array(problem.dyn.contact[side](q[:, 0], v[:, 0])[0]).ravel()
        for i in range(q.shape[1]):
            h, j, _ = problem.dyn.contact[side](q[:, i], v[:, i])
            drift = max(drift, float(np.abs(np.array(h).ravel() - h0).max()))
            speed = max(speed, float(np.abs(np.array(j) @ v[:, i]).max()))
    return drift, speed


@dataclass(frozen=True)
class OptimizeResult:
    gait: dict[str, Any]
    report: dict[str, Any]
    cache_hit: bool


def build_outputs(problem: Problem, sol: Solution, inputs: Inputs, name: str,
                  key: str, wall_s: float) -> tuple[dict[str, Any], dict[str, Any]]:
    o = problem.options
    deg = o.bezier_degree
    _, _, x0, x1 = hip_phase(problem, sol)
    t_step = problem.step_time_s
    curves: dict[str, dict[str, list[float]]] = {}
    fit: dict[str, dict[str, dict[str, float]]] = {}
    for d in DOMAINS:
        q, v = sol.q[d], sol.qd[d]
        tau, _, _ = domain_phase(problem, d, q, v)
        # Virtual constraints: the curves are the NLP's own coefficients (the fit error is the
        # output residual); otherwise the invariant-ends least-squares fit of the trajectory.
        alphas = sol.alpha[d] if d in sol.alpha else fitted_alpha(problem, d, q, v)
        key_d = GAIT_DOMAIN[d]
        curves[key_d], fit[key_d] = {}, {}
        for row, (joint, idx) in enumerate(JOINTS.items()):
            alpha = alphas[row]
            err = bernstein_basis(deg, tau) @ alpha - q[idx]
            curves[key_d][joint] = [round(float(c), 12) for c in alpha]
            fit[key_d][joint] = {"rms_rad": float(np.sqrt(np.mean(err**2))), "max_rad": float(np.abs(err).max())}
    tol = o.constraint_tol
    residual_max = max(sol.residuals.values())
    drift, foot_speed = contact_drift(problem, sol)
    converged = sol.success and residual_max <= tol
    # hip_to_socket_m: the residual thigh of the segment model, the length StancePhase adds
    # along the socket pitch to reach the hip (the base origin here) from the socket.
    phase = {"variable": "hip_x", "stance_x_start_m": x0, "stance_x_end_m": x1,
             "hip_to_socket_m": problem.segments.residual_thigh_length_m,
             "stance_duration_s": t_step, "non_stance_duration_s": t_step}
    gait = {
        "name": name,
        "description": (f"HZD gait optimisation (two domains, flat-foot stance, {o.intervals} Hermite-Simpson "
                        f"intervals per domain), degree-{deg} Bezier "
                        + ("as virtual constraints (the curves are the optimum)" if o.virtual_constraints
                           else "fitted to the optimum afterwards")
                        + ", stance over the forward hip position"),
        "source": "prosthesis gait optimize (framework/gaitopt; docs/decisions/gaitopt.md)",
        "subject": inputs.subject.name,
        "device": inputs.device.name,
        "phase": phase,
        "stance": curves["stance"],
        "non_stance": curves["non_stance"],
    }
    seg = problem.segments
    sx0, sx1 = socket_over_sole(problem, sol)
    u_max = problem.torque_limits()
    report: dict[str, Any] = {
        "gait": name,
        "converged": converged,
        "subject": {"name": inputs.subject.name, "file": str(inputs.subject_path)},
        "device": {"name": inputs.device.name, "file": str(inputs.device_path)},
        "terrain": {"file": str(inputs.terrain_path), "friction": problem.friction},
        "options": o.model_dump(),
        "cache_key": key,
        "code_version": code_version(),
        "ipopt": {"status": sol.status, "success": sol.success, "iterations": sol.iterations,
                  "solve_time_s": sol.solve_time_s, "build_time_s": sol.build_time_s},
        "stages": sol.stages,
        "wall_time_s": wall_s,
        "residual_tolerance": tol,
        "residual_max": residual_max,
        "residuals": sol.residuals,
        "contact_drift_m": drift,
        "stance_foot_speed_max": foot_speed,
        "cost_terms": sol.cost_terms,
        "bezier_fit": fit,
        "phase": phase,
        "socket_x_over_sole_m": {"stance_start": sx0, "stance_end": sx1},
        "walking": {"speed_m_s": inputs.subject.walking_speed_m_s, "step_time_s": t_step,
                    "stride_length_m": problem.stride_m,
                    "human_step_length_m": float(np.array(problem.dyn.contact["human"](
                        sol.q["hs"][:, 0], np.zeros(NQ))[0]).ravel()[0])},
        "model": {"coordinates": list(COORDINATES), "total_mass_kg": seg.tree.total_mass_kg,
                  "segment_lengths_m": {"torso": seg.torso_length_m, "thigh": seg.thigh_length_m,
                                        "shank": seg.shank_length_m, "ankle_height": seg.ankle_height_m,
                                        "foot": seg.foot_length_m, "residual_thigh": seg.residual_thigh_length_m},
                  "bodies": {b.name: {"mass_kg": b.mass_kg, "com_m": list(b.com_m), "inertia_kgm2": b.inertia_kgm2}
                             for _, b in seg.tree.bodies}},
        "torque_limits_nm": dict(zip(COORDINATES[3:], u_max.tolist(), strict=True)),
        "peak_torques_nm": {GAIT_DOMAIN[d]: dict(zip(COORDINATES[3:], np.abs(sol.u[d]).max(axis=1).tolist(),
                                                     strict=True)) for d in DOMAINS},
        "trajectory": {
            "description": ("every collocation point (knots and midpoints) of both domains; ps = prosthesis "
                            "stance (human foot swinging), hs = human stance; ground_wrench (fx, fz, my) on "
                            "the stance foot at its sole point, world axes; impacts at the end of each domain"),
            "coordinates": list(COORDINATES),
            "actuated": list(COORDINATES[3:]),
            "domains": {d: {"stance_foot": "prosthesis" if d == "ps" else "human",
                            "t_s": sol.times[d].tolist(), "q": sol.q[d].tolist(), "qd": sol.qd[d].tolist(),
                            "qdd": sol.qdd[d].tolist(), "torque_nm": sol.u[d].tolist(),
                            "ground_wrench": sol.wrench[d].tolist()} for d in DOMAINS},
            "impacts": {"human_strike": {"after": "ps", "qd_plus": sol.post_impact_qd["ps"].tolist(),
                                         "impulse": sol.impulse["ps"].tolist()},
                        "prosthesis_strike": {"after": "hs", "qd_plus": sol.post_impact_qd["hs"].tolist(),
                                              "impulse": sol.impulse["hs"].tolist()}},
        },
    }
    return gait, report


def from_cache(cdir: Path, key: str, out_path: Path) -> OptimizeResult | None:
    """The cached result under ``key``, written to ``out_path`` under its name, or None."""
    cached_gait, cached_report = cdir / f"{key}.yaml", cdir / f"{key}.report.json"
    if not (cached_gait.is_file() and cached_report.is_file()):
        return None
    report = json.loads(cached_report.read_text())
    gait = yaml.safe_load(cached_gait.read_text())
    gait["name"] = report["gait"] = out_path.stem
    out_path.parent.mkdir(parents=True, exist_ok=True)  # as a run that misses the cache does
    write_gait_yaml(gait, out_path, _header(report))
    report_path(out_path).write_text(json.dumps(report, indent=1))
    return OptimizeResult(gait, report, cache_hit=True)


def write_gait_yaml(gait: dict[str, Any], path: Path, header: str) -> None:
    text = yaml.safe_dump(gait, sort_keys=False, default_flow_style=None, width=100)
    path.write_text("".join(f"# {line}\n" for line in header.splitlines()) + text)


def _header(report: dict[str, Any]) -> str:
    fit = report["bezier_fit"]
    worst = max(v["rms_rad"] for d in fit.values() for v in d.values())
    return (f"Generated by `prosthesis gait optimize` from {Path(report['subject']['file']).name} for "
            f"{report['device']['name']}.\nIPOPT {report['ipopt']['status']} in {report['ipopt']['iterations']} "
            f"iterations; max constraint residual {report['residual_max']:.1e}; worst Bezier RMS fit "
            f"{worst:.4f} rad.\nReport: {report['gait']}.report.json")


def load_warm_start(path: Path, options: GaitOptOptions) -> tuple[Solution, dict[str, Any]]:
    """The trajectory of a stored report to start from, and what the report says about it.
    It must have this problem's collocation layout (intervals, coordinates)."""
    try:
        report = json.loads(Path(path).read_text())
        traj = report["trajectory"]
        n = len(traj["domains"]["ps"]["t_s"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise GaitOptError(f"warm start {path}: not a gait optimisation report with a trajectory ({exc})") from exc
    if n != 2 * options.intervals + 1:
        raise GaitOptError(f"warm start {path}: {n} points per domain, this problem has "
                           f"{2 * options.intervals + 1} ({options.intervals} intervals)")
    try:
        sol = solution_from_trajectory(traj)
    except ValueError as exc:
        raise GaitOptError(f"warm start {path}: {exc}") from exc
    return sol, {"report": str(path), "code_version": report.get("code_version"),
                 "options": report.get("options"), "cost_terms": report.get("cost_terms")}


def optimize(subject: str | Path, out: str | Path, device: str = "ampro3",
             options: GaitOptOptions | None = None, cache_dir: Path | None = None,
             use_cache: bool = True, print_level: int = 0, warm_start: Path | None = None) -> OptimizeResult:
    """Run (or fetch from the cache) the optimisation and write the gait file and report.
    ``warm_start``: a report whose trajectory is the initial point instead of the normative
    guess (recorded in the report under ``warm_start``)."""
    opts = options or GaitOptOptions()
    if opts.contact_model == "multicontact":
        from framework.gaitopt.multicontact import optimize_multicontact

        return optimize_multicontact(subject, out, device, opts, cache_dir, use_cache,
                                     print_level, warm_start)
    out_path = Path(out)
    inputs = load_inputs(subject, device, opts.terrain)
    warm = load_warm_start(warm_start, opts) if warm_start is not None else None
    key = cache_key(inputs, opts, warm_start)
    cdir = cache_dir or default_cache_dir()
    hit = from_cache(cdir, key, out_path) if use_cache else None
    if hit is not None:
        return hit
    t0 = time.perf_counter()
    problem = make_problem(inputs.subject, inputs.device, inputs.friction, opts)
    sol = solve(problem, print_level=print_level, warm=None if warm is None else warm[0])
    gait, report = build_outputs(problem, sol, inputs, out_path.stem, key, time.perf_counter() - t0)
    report["warm_start"] = None if warm is None else warm[1]
    if not all(math.isfinite(c) for d in ("stance", "non_stance") for j in gait[d].values() for c in j):
        raise GaitOptError(f"IPOPT ended with {sol.status} and non-finite coefficients: nothing written")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    write_gait_yaml(gait, out_path, _header(report))
    report_path(out_path).write_text(json.dumps(report, indent=1))
    if report["converged"] and use_cache:  # only a converged result is worth reusing
        cdir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out_path, cdir / f"{key}.yaml")
        shutil.copyfile(report_path(out_path), cdir / f"{key}.report.json")
    return OptimizeResult(gait, report, cache_hit=False)
