"""Markdown tables of the model_check JSON files in this folder (bench/model_check.py)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROWS = [
    ("QP plan (decision vector)", "QP's plan - plant"),
    ("all true, nominal model", "model, all inputs true"),
    ("all true, plant's parameters", "plant's parameters, all true"),
    ("all true, no armature in model", "all true, no armature"),
    ("all true, forces held at the tick's start (ZOH)", "all true, held at tick start (ZOH)"),
]
SOURCES = ["state q, qd (estimator)", "socket wrench F_f", "ground fz (insole)", "ground my (insole)",
           "ground fx (unmeasured)", "motor torque (QP's vs applied)", "friction + gear losses + stops"]


def case_table(name: str, e: dict) -> str:
    out = [f"#### {name}: falls {len(e['falls'])}, safety actions {e['safety_actions']}, knee RMSE "
           f"stance {e['knee_rmse_rad']['stance']:.3f} / swing {e['knee_rmse_rad']['swing']:.3f} rad", "",
           "| rad/s^2 RMS (knee / socket pitch) | stance | non-stance |", "|---|---|---|"]

    def cell(dom: str, key: str) -> str:
        d = e[dom].get(key) if e[dom].get("ticks") else None
        return "-" if d is None else f"{d['knee']:.1f} / {d['pitch']:.1f}"

    for key, label in ROWS:
        out.append(f"| {label} | {cell('stance', key)} | {cell('non_stance', key)} |")
    for s in SOURCES:
        out.append(f"| QP's inputs, only {s} true | {cell('stance', 'QP' + chr(39) + 's inputs, true ' + s)} | "
                   f"{cell('non_stance', 'QP' + chr(39) + 's inputs, true ' + s)} |")
    for s in SOURCES:
        out.append(f"| true inputs, only {s} as the QP had it | {cell('stance', 'true inputs, QP' + chr(39) + 's ' + s)} | "
                   f"{cell('non_stance', 'true inputs, QP' + chr(39) + 's ' + s)} |")
    for key in next((list(e[d]) for d in ("stance", "non_stance") if e[d].get("ticks")), []):
        if key.startswith("cumulative: "):
            out.append(f"| {key} | {cell('stance', key)} | {cell('non_stance', key)} |")
    for dom in ("stance", "non_stance"):
        if not e[dom].get("ticks"):
            continue
        per = e[dom]["output accel error J_y (plan - plant) per coordinate"]
        v = e[dom]["vdot"]
        out.append(f"| {dom}: output accel error J_y (plan - plant): total {e[dom]['output accel error total']:.1f}, "
                   f"knee part {per['knee']:.1f}, pitch part {per['pitch']:.1f}, ankle part {per['ankle']:.1f} | "
                   f"Vdot RMS error {v['rms_error']:.0f} | plan meets bound {v['predicted_meets_bound']:.2f}, "
                   f"plant {v['plant_meets_bound']:.2f} |")
    return "\n".join(out) + "\n"


def experiments() -> str:
    files = [("baseline", HERE / "baseline_40s.json")] + [
        (f.stem[4:], f) for f in sorted(HERE.glob("exp_*.json"))]
    out = []
    for case in ("sidewalk_opt_sensed", "rubber_sensed"):
        out += [f"#### {case}, 40 s, seed 1", "",
                "| experiment | falls | safety | knee RMSE st / sw | stance plan err knee / pitch | stance output accel err | "
                "stance plant meets CLF bound | swing plan err knee | swing plant meets bound |",
                "|---|---|---|---|---|---|---|---|---|"]
        for label, f in files:
            if not f.stat().st_size:  # a run still writing
                continue
            e = json.loads(f.read_text())["cases"].get(case)
            if e is None:
                continue
            st, sw, rm = e["stance"], e["non_stance"], e["knee_rmse_rad"]
            p = st["QP plan (decision vector)"]
            out.append(f"| {label} | {len(e['falls'])} | {e['safety_actions']} | {rm['stance']:.3f} / {rm['swing']:.3f} | "
                       f"{p['knee']:.1f} / {p['pitch']:.1f} | {st['output accel error total']:.1f} | "
                       f"{st['vdot']['plant_meets_bound']:.2f} | {sw['QP plan (decision vector)']['knee']:.1f} | "
                       f"{sw['vdot']['plant_meets_bound']:.2f} |")
        out.append("")
    return "\n".join(out)


def main() -> None:
    base = json.loads((HERE / "baseline_40s.json").read_text())
    parts = [case_table(n, e) for n, e in sorted(base["cases"].items())]
    win = HERE / "case1_window_23.70-23.96.json"
    if win.exists():
        parts.append(case_table("case 1 window t = 23.70-23.96 s (sidewalk, optimized gait, sensed)",
                                json.loads(win.read_text())["cases"]["sidewalk_opt_sensed"]))
    for f in sorted(HERE.glob("case2_after_lift_off_*.json")):
        window = f.stem.split("_")[-1]
        parts.append(case_table(f"case 2: non-stance {window} s after lift-off (sidewalk, optimized gait, sensed)",
                                json.loads(f.read_text())["cases"]["sidewalk_opt_sensed"]))
    parts.append(experiments())
    sys.stdout.write("\n".join(parts))


if __name__ == "__main__":
    main()
