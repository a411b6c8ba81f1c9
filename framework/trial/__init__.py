"""Trials: the trial model, the recorder process, MCAP records, reports,
replay and the paper's evaluation protocol.

Entry points the CLI wires: :func:`report_main`, :func:`replay_main`,
:func:`evaluate_main` (imported lazily so ``import framework.trial`` stays cheap).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


def report_main(trial_dir: Path) -> Path:
    """Write the trial's HTML report and figures; returns the HTML path."""
    from framework.trial.report import write_report

    return write_report(trial_dir)


def replay_main(trial_dir: Path, controller: str, overrides: list[str]) -> dict[str, Any]:
    """Replay the recorded sensor stream through ``controller``; returns the comparison."""
    from framework.trial.replay import replay_trial

    return replay_trial(trial_dir, controller, overrides).as_dict()


def evaluate_main(protocol: Path, out: Path, workers: int, executor: str,
                  address: str | None) -> Path:
    """Run an evaluation protocol; returns the ``results.json`` path."""
    from framework.trial.evaluation import run_evaluation

    return run_evaluation(protocol, out, workers=workers, executor=executor, address=address)


__all__ = ["evaluate_main", "replay_main", "report_main"]
