"""Markdown tables and the criterion's verdict for the friction_model runs (friction_runs_40s.json,
model_check friction_off_40s.json / friction_on_40s.json; docs/decisions/control.md, "Friction in
the QP's model", criterion written before the runs)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from statistics import mean
from typing import Any

HERE = Path(__file__).resolve().parent


def runs_tables(runs: list[dict[str, Any]]) -> tuple[str, dict[str, bool]]:
    out = ["| terrain | gait | friction | falls | safety actions (by kind) | torque_saturated | "
           "knee RMSE stance (seeds 1/2/3; mean) | swing (seeds; mean) |", "|---|---|---|---|---|---|---|---|"]
    ok = {"1 no fall": True, "2 safety actions": True, "3 knee RMSE": True}
    terrains = list(dict.fromkeys(r["terrain"] for r in runs))
    gaits = list(dict.fromkeys(r["gait"] for r in runs))
    for terrain in terrains:
        per_terrain = {}
        for gait in gaits:
            cell: dict[str, list[dict[str, Any]]] = {}
            for fm in ("none", "device"):
                sel = sorted((r for r in runs if (r["terrain"], r["gait"], r["friction_model"]) == (terrain, gait, fm)),
                             key=lambda r: r["seed"])
                cell[fm] = sel
                kinds: Counter[str] = Counter()
                for r in sel:
                    kinds.update({k: v for k, v in r["by_kind"].items() if k != "torque_saturated"})
                falls = sum(len(r["falls"]) for r in sel)
                st = [r["knee_rmse_stance"] for r in sel]
                sw = [r["knee_rmse_swing"] for r in sel]

                def fmt(v: list[float | None]) -> str:
                    if any(x is None for x in v):
                        return "/".join("-" if x is None else f"{x:.3f}" for x in v)
                    return "/".join(f"{x:.3f}" for x in v) + f"; {mean(v):.3f}"  # type: ignore[arg-type]

                sat = sum(r["by_kind"].get("torque_saturated", 0) for r in sel)
                acts = sum(r["safety_actions"] for r in sel)
                by = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) or "-"
                out.append(f"| {terrain} | {gait} | {fm} | {falls} | {acts} ({by}) | {sat} | {fmt(st)} | {fmt(sw)} |")
            off, on = cell["none"], cell["device"]
            for a, b in zip(off, on, strict=True):
                if b["falls"] and not a["falls"]:
                    ok["1 no fall"] = False
            per_terrain[gait] = (sum(r["safety_actions"] for r in off), sum(r["safety_actions"] for r in on))
            for key in ("knee_rmse_stance", "knee_rmse_swing"):
                vo = [r[key] for r in off]
                vn = [r[key] for r in on]
                if any(v is None for v in vo + vn):
                    ok["3 knee RMSE"] = False
                    continue
                spread = max(vo) - min(vo)
                if mean(vn) > mean(vo) + spread:
                    ok["3 knee RMSE"] = False
                    out.append(f"| {terrain} | {gait} | criterion 3 fails | {key}: on {mean(vn):.3f} > off "
                               f"{mean(vo):.3f} + spread {spread:.3f} | | | | |")
        off_acts = sum(v[0] for v in per_terrain.values())
        on_acts = sum(v[1] for v in per_terrain.values())
        if on_acts > off_acts:
            ok["2 safety actions"] = False
            out.append(f"| {terrain} | both | criterion 2 fails | safety actions on {on_acts} > off {off_acts} | | | | |")
    return "\n".join(out), ok


def plan_table(off: dict[str, Any], on: dict[str, Any]) -> tuple[str, bool]:
    out = ["| case | friction | falls | safety actions | knee RMSE stance / swing | plan knee error stance | "
           "non-stance | socket pitch stance / non-stance | reconstruction - plan (knee, stance / non-stance) |",
           "|---|---|---|---|---|---|---|---|---|"]
    lower = True
    for case in off["cases"]:
        for label, d in (("none", off), ("device", on)):
            e = d["cases"][case]
            p_st, p_ns = (e[dom]["QP plan (decision vector)"] for dom in ("stance", "non_stance"))
            rc = [e[dom]["reconstruction - plan"]["knee"] for dom in ("stance", "non_stance")]
            r = e["knee_rmse_rad"]
            out.append(f"| {case} | {label} | {len(e['falls'])} | {e['safety_actions']} | "
                       f"{r['stance']:.3f} / {r['swing']:.3f} | {p_st['knee']:.1f} | {p_ns['knee']:.1f} | "
                       f"{p_st['pitch']:.1f} / {p_ns['pitch']:.1f} | {rc[0]:.2f} / {rc[1]:.2f} |")
        a, b = off["cases"][case], on["cases"][case]
        for dom in ("stance", "non_stance"):
            if b[dom]["QP plan (decision vector)"]["knee"] >= a[dom]["QP plan (decision vector)"]["knee"]:
                lower = False
    return "\n".join(out), lower


def main() -> None:
    runs = json.loads((HERE / "friction_runs_40s.json").read_text())["runs"]
    table, ok = runs_tables(runs)
    print("### friction_model none vs device: 40 s, seeds 1-3 (force-sensing id_clf_qp)\n")
    print(table)
    off_p, on_p = HERE / "friction_off_40s.json", HERE / "friction_on_40s.json"
    if off_p.exists() and on_p.exists():
        ptable, lower = plan_table(json.loads(off_p.read_text()), json.loads(on_p.read_text()))
        print("\n### model_check, 40 s seed 1: plan error (rad/s^2 RMS)\n")
        print(ptable)
        ok["4 plan error lower"] = lower
    print("\n### criterion\n")
    for k, v in ok.items():
        print(f"- {k}: {'holds' if v else 'FAILS'}")
    ka = HERE / "friction_runs_knee_ankle_40s.json"
    if ka.exists():
        table, ok = runs_tables(json.loads(ka.read_text())["runs"])
        print("\n### knee_ankle_id_clf_qp, friction_model none vs device: 40 s, seeds 1-3\n")
        print(table)
        print("\n### knee-ankle criterion (1-3)\n")
        for k, v in ok.items():
            print(f"- {k}: {'holds' if v else 'FAILS'}")


if __name__ == "__main__":
    main()
