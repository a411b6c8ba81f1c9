"""The ``prosthesis`` command line."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from framework.config import ConfigError, load_config
from framework.config.loader import run_config_schema
from framework.registry import GROUPS, default_registry

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Model-based control of powered prostheses: run, validate, inspect.")
gait_app = typer.Typer(no_args_is_help=True, help="Gait library tools.")
app.add_typer(gait_app, name="gait")
trial_app = typer.Typer(help="Deprecated: use `prosthesis trials`.", no_args_is_help=True, hidden=True)
app.add_typer(trial_app, name="trial")


@trial_app.command("repair", deprecated=True)
def trial_repair(trial: Annotated[Path, typer.Argument(help="trial directory")]) -> None:
    """Deprecated spelling of `prosthesis trials repair TRIAL` (the record only)."""
    from framework.clinic.cli import repair_one_record

    typer.echo("`prosthesis trial repair` is now `prosthesis trials repair`", err=True)
    typer.echo(repair_one_record(trial))


from framework.clinic.cli import model_app, study_app, subjects_app, trials_app  # noqa: E402

app.add_typer(subjects_app, name="subjects")
app.add_typer(trials_app, name="trials")
app.add_typer(study_app, name="study")
app.add_typer(model_app, name="model")

SetOption = Annotated[list[str] | None, typer.Option("--set", help="override: dotted.path=value (repeatable)")]
JsonOption = Annotated[bool, typer.Option("--json", help="machine-readable output")]


def _fail_config(exc: ConfigError) -> None:
    typer.echo(exc.message, err=True)
    raise typer.Exit(2)


def _load(config: Path, overrides: list[str] | None) -> Any:
    try:
        return load_config(config, overrides or [])
    except ConfigError as exc:
        _fail_config(exc)


@app.command()
def run(config: Path, duration: Annotated[float | None, typer.Option(help="stop after S seconds (loop clock)")] = None,
        set_: SetOption = None, as_json: JsonOption = False,
        record: Annotated[str | None, typer.Option("--record", help="record the trial under DIR")] = None) -> None:
    """Run a trial: the control loop, plus recorder and dashboard if configured."""
    from framework.run import run as run_trial

    overrides = list(set_ or [])
    loaded = _load(config, overrides)  # validate fully before anything starts
    if loaded.dashboard.enabled:
        typer.echo(f"dashboard: http://{loaded.dashboard.host}:{loaded.dashboard.port}/ "
                   f"({'Ctrl-C stops the trial' if duration is None and loaded.duration_s is None else 'until the run ends'})")
    from framework.manager import ControllerLoadError
    from framework.registry import PluginError
    from framework.run import RecordingSetupError
    from framework.telemetry import MailboxError, RingError
    from hal.errors import HalError

    try:
        summary = run_trial(str(config), overrides, duration_s=duration, record_dir=record,
                            on_trial_dir=lambda path: typer.echo(f"trial_dir={path}"))
    except ConfigError as exc:
        _fail_config(exc)
        return
    except (HalError, ControllerLoadError, PluginError, RecordingSetupError, MailboxError, RingError) as exc:
        typer.echo(f"cannot start the run: {exc}", err=True)
        raise typer.Exit(2) from exc
    if as_json:
        typer.echo(json.dumps(summary, default=float))
    else:
        lat = summary["lateness_us"]
        typer.echo(f"{summary['ticks']} ticks in {summary['duration_s']:.2f} s at {summary['rate_hz']:.1f} Hz "
                   f"(target {summary['target_rate_hz']:g}); lateness p99 {lat['p99']:.1f} us; "
                   f"overruns {summary['overruns']}; stop: {summary['stop_reason']}")
        if "walking" in summary:
            w = summary["walking"]
            typer.echo(f"walking: {w['steps']} steps, knee RMSE {w['knee_rmse_rad']}")


@app.command()
def validate(config: Path, set_: SetOption = None) -> None:
    """Check a config (both phases) without starting anything."""
    loaded = _load(config, set_)
    slots = ", ".join(f"{name}={slot.type}" for name, slot in loaded.controllers.slots.items())
    typer.echo(f"{config}: ok (device {loaded.device.name}, subject {loaded.subject.name}, "
               f"hal {loaded.hal.mode}, controllers {slots})")


@app.command()
def plugins(as_json: JsonOption = False) -> None:
    """List registered controller and device plugins."""
    registry = default_registry()
    listing = {group: [{"name": i.name, "target": i.target, "distribution": i.distribution}
                       for i in registry.infos(group)] for group in GROUPS}
    if as_json:
        typer.echo(json.dumps(listing))
        return
    for group in GROUPS:
        typer.echo(f"{group}:")
        for item in listing[group]:
            typer.echo(f"  {item['name']:<28} {item['target']}  [{item['distribution']}]")


@app.command()
def schema(out: Annotated[Path | None, typer.Option(help="write to a file")] = None) -> None:
    """Export the JSON Schema of the run config."""
    text = json.dumps(run_config_schema(), indent=2)
    if out is None:
        typer.echo(text)
    else:
        out.write_text(text)


@app.command()
def dashboard(config: Path, set_: SetOption = None) -> None:
    """Serve the dashboard for a running trial (attaches to its telemetry)."""
    _load(config, set_)
    argv = [sys.executable, "-m", "dashboard", str(config)]
    for item in set_ or []:
        argv += ["--set", item]
    raise typer.Exit(subprocess.call(argv))


@app.command()
def bench(name: Annotated[str, typer.Argument(help="benchmark script in bench/, without .py")],
          args: Annotated[list[str] | None, typer.Argument()] = None) -> None:
    """Run a benchmark script from bench/ (prints JSON)."""
    root = Path(__file__).resolve().parent.parent / "bench"
    script = root / f"{name}.py"
    if not script.is_file():
        known = ", ".join(sorted(p.stem for p in root.glob("*.py"))) or "none"
        typer.echo(f"no benchmark '{name}' (known: {known})", err=True)
        raise typer.Exit(2)
    raise typer.Exit(subprocess.call([sys.executable, str(script), *(args or [])]))


@gait_app.command("fit")
def gait_fit(subject: Annotated[Path, typer.Argument(help="subject file (configs/subjects/...)")],
             out: Annotated[Path, typer.Option(help="gait file to write")],
             degree: Annotated[int, typer.Option(min=3, max=12)] = 6,
             device: Annotated[str, typer.Option(help="device file name or path")] = "ampro3") -> None:
    """Fit Bezier gait curves to normative kinematics for a subject."""
    from framework.gaitfit import gait_fit_command

    try:
        result = gait_fit_command(subject, out, degree=degree, device=device)
    except ConfigError as exc:
        _fail_config(exc)
        return
    rms = ", ".join(f"{k} {v:.4f} rad" for k, v in result.rms_rad.items())
    typer.echo(f"wrote {out} (RMS fit error: {rms})")


@gait_app.command("optimize")
def gait_optimize(subject: Annotated[str, typer.Argument(help="subject file or name (configs/subjects/...)")],
                  out: Annotated[Path, typer.Option(help="gait file to write (report: FILE.report.json)")],
                  device: Annotated[str, typer.Option(help="device file name or path")] = "ampro3",
                  terrain: Annotated[str, typer.Option(help="terrain file (friction)")] = "rubber_floor",
                  intervals: Annotated[int, typer.Option(min=2, max=80, help="collocation intervals per domain")] = 20,
                  cache_dir: Annotated[Path | None, typer.Option(help="cache directory")] = None,
                  no_cache: Annotated[bool, typer.Option("--no-cache", help="always solve")] = False,
                  verbose: Annotated[bool, typer.Option("--verbose", help="IPOPT iteration log")] = False,
                  warm_start: Annotated[Path | None, typer.Option(
                      help="start from this report's trajectory, not the normative guess")] = None,
                  contact: Annotated[str, typer.Option(
                      help="flat_foot (two domains) or multicontact (heel rocker, toe roll)")] = "flat_foot") -> None:
    """HZD gait optimisation of the amputee-prosthesis biped (paper section IV)."""
    from framework.gaitopt.command import GaitOptError, optimize
    from framework.gaitopt.nlp import GaitOptOptions

    if contact not in ("flat_foot", "multicontact"):
        typer.echo(f"gait optimize: --contact must be flat_foot or multicontact, not '{contact}'", err=True)
        raise typer.Exit(2)
    try:
        result = optimize(subject, out, device=device,
                          options=GaitOptOptions(terrain=terrain, intervals=intervals, contact_model=contact,
                                                 virtual_constraints=contact != "multicontact"),
                          cache_dir=cache_dir, use_cache=not no_cache, print_level=5 if verbose else 0,
                          warm_start=warm_start)
    except ConfigError as exc:
        _fail_config(exc)
        return
    except GaitOptError as exc:
        typer.echo(f"gait optimize: {exc}", err=True)
        raise typer.Exit(2) from exc
    r = result.report
    typer.echo(f"wrote {out} ({'cached, ' if result.cache_hit else ''}IPOPT {r['ipopt']['status']}, "
               f"{r['ipopt']['iterations']} iterations, {r['ipopt']['solve_time_s']:.1f} s; "
               f"max residual {r['residual_max']:.1e})")
    if not r["converged"]:
        typer.echo("gait optimize: not converged (see the report)", err=True)
        raise typer.Exit(1)


@app.command("insole-sender")
def insole_sender(host: Annotated[str, typer.Option(help="controller address")] = "127.0.0.1",
                  port: Annotated[int, typer.Option(min=1, max=65535)] = 9870,
                  source: Annotated[str, typer.Option(help="simulated | replay")] = "simulated",
                  rate: Annotated[float, typer.Option(help="scan rate, Hz")] = 200.0,
                  duration: Annotated[float | None, typer.Option(help="stop after S seconds")] = None,
                  replay: Annotated[str | None, typer.Option(help="recording for source 'replay'")] = None,
                  hmac_key_file: Annotated[str | None, typer.Option(
                      help="sign frames with the HMAC-SHA256 key in this file (hex)")] = None,
                  hmac_key_env: Annotated[str | None, typer.Option(
                      help="sign frames with the key in this environment variable (hex)")] = None) -> None:
    """The program on the insole computer: scans to UDP frames."""
    from hal.insole_sender import InsoleSenderError, insole_sender_main

    try:
        sent = insole_sender_main(host, port, source=source, rate_hz=rate, duration_s=duration,
                                  replay_path=replay, hmac_key_file=hmac_key_file,
                                  hmac_key_env=hmac_key_env)
    except InsoleSenderError as exc:
        typer.echo(f"insole-sender: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(f"sent {sent} frames")


@app.command()
def report(trial: Annotated[Path, typer.Argument(help="trial directory")]) -> None:
    """Write a trial's HTML report and PNG figures."""
    from framework.trial import report_main

    typer.echo(f"report: {report_main(trial)}")


@app.command()
def replay(trial: Annotated[Path, typer.Argument(help="trial directory")],
           controller: Annotated[str, typer.Option(help="knee controller to replay through")],
           set_: SetOption = None, as_json: JsonOption = False) -> None:
    """Run a recorded sensor stream through a controller offline."""
    from framework.trial import replay_main

    result = replay_main(trial, controller, list(set_ or []))
    typer.echo(json.dumps(result, default=float) if as_json else
               "\n".join(f"{k}: {v}" for k, v in result.items()))


@app.command()
def evaluate(protocol: Annotated[Path, typer.Argument(help="protocol file (configs/protocols/...)")],
             out: Annotated[Path, typer.Option(help="output directory")],
             workers: Annotated[int, typer.Option(min=1)] = max(1, (os.cpu_count() or 2)),
             executor: Annotated[str, typer.Option(help="local | ray")] = "local",
             address: Annotated[str | None, typer.Option(help="Ray cluster address")] = None) -> None:
    """Run the paper's evaluation protocol in simulation."""
    from framework.trial import evaluate_main

    typer.echo(f"results: {evaluate_main(protocol, out, workers, executor, address)}")


def main() -> None:
    logging.basicConfig(level=os.environ.get("PROSTHESIS_LOG", "WARNING"),
                        format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
