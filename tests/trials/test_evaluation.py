"""The evaluation on a tiny protocol (real simulated trials): results format,
tables, figures, local and Ray executors giving the same results."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from framework.config import ConfigError
from framework.trial import evaluate_main
from framework.trial.evaluation import run_evaluation
from framework.trial.executors import EvaluationError
from framework.trial.protocol import expand, load_protocol, unique_jobs
from tests.trials.synthetic import REPO

SWEEP = """\
name: tiny_sweep
base:
  device: ampro3
  hal: {mode: sim}
  gait: normative
  controllers:
    ankle: {type: ankle_setpoint_pd}
seeds: [0]
trial: {steps: 4, steps_per_cycle: 1, warmup_cycles: 1, scored_cycles: 2, margin_s: 1.0}
shared_gains: {epsilon: 0.1}
controllers:
  id_clf_qp: {type: id_clf_qp}
  pd: {type: pd, params: {gain_source: epsilon}}
  pd_tuned: {type: pd}
epsilon_sweep: {values: [0.05, 0.034], controllers: [id_clf_qp, pd], max_stance_saturation: 1.0}
tables:
  - {name: controllers, terrains: [rubber_floor], subjects: [subject1],
     controllers: [id_clf_qp, pd, pd_tuned], rows: controller, columns: subject}
"""
TINY = """\
name: tiny
description: two controllers, one subject, two seeds
base:
  device: ampro3
  hal: {mode: sim}
  gait: normative
  controllers:
    ankle: {type: ankle_setpoint_pd}
seeds: [0, 1]
trial: {steps: 4, steps_per_cycle: 1, warmup_cycles: 1, scored_cycles: 2, margin_s: 1.0}
shared_gains: {epsilon: 0.1}
controllers:
  id_clf_qp: {type: id_clf_qp}
  pd: {type: pd}
tables:
  - {name: controllers, terrains: [rubber_floor], subjects: [subject1],
     controllers: [id_clf_qp, pd], rows: controller, columns: subject}
labels: {id_clf_qp: Sensor, pd: PD Control, subject1: Subject 1}
"""
CELL_KEYS = {"table", "terrain", "subject", "controller", "stance_rmse_rad", "swing_rmse_rad",
             "steps", "falls", "seeds", "trials", "n_complete", "complete_seeds", "cycles_scored",
             "epsilon", "stance_saturation_max", "safety_events"}


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(TINY)
    return path


def test_paper_protocol_expands_to_both_tables_with_shared_trials() -> None:
    protocol = load_protocol(REPO / "configs/protocols/paper.yaml")
    cells = expand(protocol)
    tables = {k.table for k in cells}
    assert tables == {"terrains", "controllers"}
    assert len([k for k in cells if k.table == "terrains"]) == 8
    assert len([k for k in cells if k.table == "controllers"]) == 10
    # rubber floor / subject 1 / two ID-CLF-QPs are in both tables but run once per seed
    assert len(unique_jobs(cells)) == (18 - 2) * len(protocol.seeds)
    assert len(protocol.seeds) == 5
    assert protocol.trial.cycles >= 30
    sweep = protocol.epsilon_sweep
    assert sweep is not None and sweep.values == [0.1, 0.05, 0.034, 0.025]
    assert sweep.max_stance_saturation == 0.01 and sweep.require_complete
    assert set(sweep.controllers) == {"id_clf_qp", "id_clf_qp_no_sensor", "id_clf_qp_force_estimate", "pd"}
    # the matched PD reports the shared epsilon, the tuned PD none
    from framework.trial.executors import job_epsilon
    from framework.trial.protocol import TrialJob
    assert job_epsilon(protocol, TrialJob("rubber_floor", "subject1", "pd", 0)) == 0.1
    assert job_epsilon(protocol, TrialJob("rubber_floor", "subject1", "pd_tuned", 0)) is None


def test_epsilon_criterion_picks_the_stiffest_admissible_value_whatever_the_ranking() -> None:
    from framework.trial.evaluation import choose_epsilon
    from framework.trial.protocol import EpsilonSweep

    sweep = EpsilonSweep(values=[0.1, 0.05, 0.034, 0.025], controllers=["a", "b"])

    def cell(ctrl: str, eps: float, sat: float, complete: int = 5, rmse: float = 0.05) -> dict[str, object]:
        return {"controller": ctrl, "epsilon": eps, "stance_saturation_max": sat, "n_complete": complete,
                "trials": 5, "falls": 5 - complete, "stance_rmse_rad": {"mean": rmse, "std": 0.0}}

    cells = [cell("a", 0.1, 0.0, complete=4), cell("b", 0.1, 0.0),          # a fell once at 0.1
             cell("a", 0.05, 0.002), cell("b", 0.05, 0.0, rmse=0.2),
             cell("a", 0.034, 0.009), cell("b", 0.034, 0.0, rmse=0.01),      # best RMSE ...
             cell("a", 0.025, 0.02), cell("b", 0.025, 0.0, rmse=0.001)]      # ... and a saturates here
    choice = choose_epsilon(sweep, cells)
    assert choice["epsilon"] == 0.034 and choice["criterion_met"]
    per = {p["epsilon"]: p for p in choice["per_epsilon"]}
    assert not per[0.1]["eligible"] and "4 of 5" in per[0.1]["reasons"][0]
    assert not per[0.025]["eligible"] and "2.00 %" in per[0.025]["reasons"][0]
    # nothing qualifies: the softest value, flagged
    worst = [{**c, "n_complete": 0} for c in cells]
    assert choose_epsilon(sweep, worst) == {**choose_epsilon(sweep, worst), "epsilon": 0.1, "criterion_met": False}


def test_tables_say_when_a_cell_rests_on_fewer_trials_than_seeds(tiny: Path) -> None:
    from framework.trial.evaluation import table_markdown

    protocol = load_protocol(tiny)
    base = {"table": "controllers", "terrain": "rubber_floor", "subject": "subject1", "seeds": [0, 1],
            "trials": 2, "steps": 30, "epsilon": 0.1}
    cells = [
        {**base, "controller": "id_clf_qp", "stance_rmse_rad": {"mean": 0.05, "std": 0.01},
         "swing_rmse_rad": {"mean": 0.08, "std": 0.02}, "falls": 0, "n_complete": 2, "cycles_scored": 4},
        {**base, "controller": "pd", "stance_rmse_rad": {"mean": 0.07, "std": 0.0},
         "swing_rmse_rad": {"mean": 0.09, "std": 0.0}, "falls": 1, "n_complete": 1, "cycles_scored": 2},
    ]
    text = table_markdown(protocol, protocol.tables[0], cells)
    assert "| Sensor | 0.0500 ± 0.0100 | 0.0800 ± 0.0200 |" in text
    assert "| PD Control | 0.0700 ± 0.0000 (1/2) | 0.0900 ± 0.0000 (1/2) |" in text
    assert "Trials: 4; complete (all 2 scored cycles, no fall): 3; scored cycles: 6; falls: 1" in text
    assert "PD Control / rubber_floor / Subject 1: 1 of 2 (1 falls)" in text
    cells[1].update(n_complete=0, stance_rmse_rad={"mean": None, "std": None})
    assert "| PD Control | n/a (0/2) |" in table_markdown(protocol, protocol.tables[0], cells)


def test_protocol_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(TINY.replace("controllers: [id_clf_qp, pd]", "controllers: [id_clf_qp, nope]"))
    with pytest.raises(ConfigError, match="nope"):
        load_protocol(bad)
    missing = tmp_path / "missing.yaml"
    missing.write_text(TINY.replace("subjects: [subject1]", "subjects: [subject9]"))
    with pytest.raises(EvaluationError, match="subject9"):
        run_evaluation(missing, tmp_path / "out", progress=False)


@pytest.mark.slow
def test_tiny_evaluation_local_then_ray_gives_identical_results(tiny: Path, tmp_path: Path) -> None:
    local = evaluate_main(tiny, tmp_path / "local", 2, "local", None)
    results = json.loads(local.read_text())
    cells = results["cells"]
    assert [c["controller"] for c in cells] == ["id_clf_qp", "pd"]
    for cell in cells:
        assert set(cell) == CELL_KEYS
        assert set(cell["stance_rmse_rad"]) == {"mean", "std"}
        assert cell["seeds"] == [0, 1]
        assert cell["steps"] >= 4
        assert 0.0 < cell["stance_rmse_rad"]["mean"] < 1.0
    detail = json.loads((tmp_path / "local" / "run.json").read_text())["trials_detail"]
    sensor = [d["stance_rmse_rad"] for k, d in detail.items() if "-id_clf_qp-" in k]
    assert cells[0]["stance_rmse_rad"]["mean"] == pytest.approx(sum(sensor) / 2)
    tables = (tmp_path / "local" / "tables.md").read_text()
    assert "| Sensor |" in tables and "| PD Control |" in tables and "Stance Subject 1" in tables
    assert (tmp_path / "local" / "figure_controllers.png").stat().st_size > 10_000
    ray_results = evaluate_main(tiny, tmp_path / "ray", 2, "ray", None)
    assert json.loads(ray_results.read_text()) == results


@pytest.mark.slow
def test_sweep_runs_first_and_its_criterion_sets_the_headline_epsilon(tmp_path: Path) -> None:
    path = tmp_path / "sweep.yaml"
    path.write_text(SWEEP)
    results = json.loads(run_evaluation(path, tmp_path / "out", workers=2, progress=False).read_text())
    sweep = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert {(c["controller"], c["epsilon"]) for c in sweep["cells"]} == {
        (c, e) for c in ("id_clf_qp", "pd") for e in (0.05, 0.034)}
    chosen = sweep["choice"]["epsilon"]
    eligible = [p["epsilon"] for p in sweep["choice"]["per_epsilon"] if p["eligible"]]
    assert chosen == (min(eligible) if eligible else 0.05)
    by_ctrl = {c["controller"]: c for c in results["cells"]}
    assert by_ctrl["id_clf_qp"]["epsilon"] == chosen and by_ctrl["pd"]["epsilon"] == chosen
    assert by_ctrl["pd_tuned"]["epsilon"] is None
    # the table's id_clf_qp trial is the sweep's trial at the chosen epsilon (run once)
    twin = next(c for c in sweep["cells"] if c["controller"] == "id_clf_qp" and c["epsilon"] == chosen)
    assert by_ctrl["id_clf_qp"]["stance_rmse_rad"] == twin["stance_rmse_rad"]
    run = json.loads((tmp_path / "out" / "run.json").read_text())
    assert run["trials"] == 5 and run["headline_epsilon"] == chosen  # 4 sweep + the tuned PD
    # the run says which numerics its bits are (framework/_numerics.py)
    assert run["numerics"]["OPENBLAS_CORETYPE"] == os.environ.get("OPENBLAS_CORETYPE", "")
    assert run["numerics"]["numpy_sin_float64"] and "X86_V4" not in run["numerics"]["numpy_sin_float64"]
    assert (tmp_path / "out" / "figure_sweep.png").stat().st_size > 10_000
    assert "Headline epsilon" in (tmp_path / "out" / "tables.md").read_text()


def test_sensitivity_protocol_varies_one_thing_at_a_time() -> None:
    from framework.config.loader import load_config  # noqa: F401 - the job configs must validate
    from framework.trial.executors import job_config_data
    from framework.trial.protocol import TrialJob

    protocol = load_protocol(REPO / "configs/protocols/sensitivity.yaml")
    cells = expand(protocol)
    assert len(protocol.variants) == 9
    assert len(unique_jobs(cells)) == 10 * 8 * 3  # (nominal + 9 variants) x 8 cells x 3 seeds
    assert {k.variant for k in cells} == {"", *protocol.variants}
    nominal = job_config_data(protocol, TrialJob("grass", "subject1", "id_clf_qp", 0), "x")
    soft = job_config_data(protocol, TrialJob("grass", "subject1", "id_clf_qp", 0, variant="stiffness_x0.5"), "x")
    heavy = job_config_data(protocol, TrialJob("grass", "subject1", "id_clf_qp", 0, variant="mass_+15pct"), "x")
    noisy = job_config_data(protocol, TrialJob("grass", "subject1", "id_clf_qp", 0, variant="noise_x2"), "x")
    import yaml
    k0 = yaml.safe_load(Path(nominal["sim"]["terrain"]).read_text())["stiffness"]
    k1 = yaml.safe_load(Path(soft["sim"]["terrain"]).read_text())["stiffness"]
    assert k1 == pytest.approx(0.5 * float(k0))
    assert heavy["subject"]["mass_kg"] == pytest.approx(1.15 * nominal["subject"]["mass_kg"])
    assert noisy["sim"]["sensors"]["imu"]["accel_bias_mg"] == 40.0
    assert noisy["sim"]["sensors"]["load_cell"]["delay_s"] == 0.006  # the rest of the base stays
    assert TrialJob("grass", "subject1", "id_clf_qp", 0, variant="noise_x2").key.endswith("-noise_x2")
