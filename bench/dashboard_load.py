"""Dashboard load: does serving clients disturb the 1 kHz control loop?

Runs the real loop (``prosthesis run configs/bench_stand.yaml`` at 1 kHz,
real time) with the dashboard as a separate process, three times: 0 clients
(baseline), 3 headless ``/ws/telemetry`` clients, 0 clients again (so the
noise of this machine shows as the spread of the two baselines). Prints one
JSON object: loop lateness p99 and overruns per phase, the dashboard's CPU,
bytes/s per client, and tick-to-client latency p50/p95 (client receive time
minus the tick's ``wall_ns``), and the loop rate the dashboard reports
(``/api/state``, from the ticks' wall stamps over its 1 s window) beside the
loop's own achieved rate: the real-time counterpart of the dashboard test that
checks the same arithmetic on synthetic stamps.

    .venv/bin/python bench/dashboard_load.py [--seconds 8] [--clients 3] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
from websockets.sync.client import connect

REPO = Path(__file__).resolve().parents[1]
TOKEN = "bench-operator-token"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@contextlib.contextmanager
def _dashboard(overrides: list[str], env: dict[str, str], stop: dict[str, Any],
               grace_s: float = 10.0) -> Iterator[subprocess.Popen[bytes]]:
    """The dashboard process; on exit SIGTERM, then SIGKILL after ``grace_s``. How long
    it took and whether it needed the kill go into ``stop`` (a stuck shutdown shows)."""
    argv = [sys.executable, "-m", "dashboard", str(REPO / "configs/bench_stand.yaml"),
            "--log-level", "WARNING"]
    for item in overrides:
        argv += ["--set", item]
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        stop["killed"] = False
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            stop["killed"] = True
        stop["stop_s"] = round(time.monotonic() - t0, 2)


class StatePoller(threading.Thread):
    """Samples the loop and device rates the dashboard reports while the loop is live."""

    def __init__(self, base: str) -> None:
        super().__init__(daemon=True)
        self.base = base
        self.loop_rate_hz: list[float] = []
        self.device_rate_hz: dict[str, list[float]] = {}
        self.stop_flag = threading.Event()

    def run(self) -> None:
        while not self.stop_flag.wait(0.25):
            with contextlib.suppress(httpx.HTTPError, ValueError, KeyError):
                body = httpx.get(f"{self.base}/api/state", headers={"Authorization": f"Bearer {TOKEN}"},
                                 timeout=1).json()
                if body["loop"]["status"] != "live" or body["loop"]["rate_hz"] is None:
                    continue
                self.loop_rate_hz.append(float(body["loop"]["rate_hz"]))
                for dev in body["devices"]:
                    if dev["rate_hz"] is not None:
                        self.device_rate_hz.setdefault(dev["name"], []).append(float(dev["rate_hz"]))

    def summary(self) -> dict[str, Any]:
        rates = np.array(self.loop_rate_hz)
        return {"n": int(rates.size),
                "loop_rate_hz_p50": float(np.median(rates)) if rates.size else None,
                "loop_rate_hz_min": float(rates.min()) if rates.size else None,
                "device_rate_hz_p50": {k: float(np.median(v)) for k, v in self.device_rate_hz.items()}}


class Client(threading.Thread):
    """A headless telemetry client: counts bytes and tick-to-client latency."""

    def __init__(self, url: str) -> None:
        super().__init__(daemon=True)
        self.url = url
        self.bytes = 0
        self.latency_ms: list[float] = []
        self.stop_flag = threading.Event()
        self.error = ""

    def run(self) -> None:
        try:
            with connect(self.url, additional_headers={"Authorization": f"Bearer {TOKEN}"},
                         max_size=None) as ws:
                while not self.stop_flag.is_set():
                    try:
                        raw = ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    now = time.time_ns()
                    self.bytes += len(raw)
                    msg = msgpack.unpackb(raw)
                    if msg.get("type") == "frame" and msg.get("wall_ns"):
                        self.latency_ms.append((now - int(msg["wall_ns"])) / 1e6)
        except Exception as exc:  # reported in the JSON, never silently
            self.error = f"{type(exc).__name__}: {exc}"


def _phase(seconds: float, clients: int, name: str, port: int, env: dict[str, str],
           warmup_s: float = 1.0, stop_grace_s: float = 10.0) -> dict[str, Any]:
    loop_argv = [str(REPO / ".venv/bin/prosthesis"), "run", str(REPO / "configs/bench_stand.yaml"),
                 "--duration", str(seconds), "--json", "--set", f"telemetry.name={name}",
                 "--set", "scheduler.rate_hz=1000", "--set", "dashboard.enabled=false"]
    dash_overrides = [f"telemetry.name={name}", f"dashboard.port={port}", "dashboard.enabled=true"]
    stop: dict[str, Any] = {}
    with _dashboard(dash_overrides, env, stop, stop_grace_s) as dash:
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the dashboard is up (and waiting for the loop)
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{base}/api/state", headers={"Authorization": f"Bearer {TOKEN}"},
                             timeout=1).status_code == 200:
                    break
            time.sleep(0.1)
        loop = subprocess.Popen(loop_argv, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL)
        time.sleep(warmup_s)  # attach, warm up
        workers = [Client(f"ws://127.0.0.1:{port}/ws/telemetry") for _ in range(clients)]
        for worker in workers:
            worker.start()
        poller = StatePoller(base)
        poller.start()
        cpu0, t0 = _cpu_s(dash.pid), time.monotonic()
        out, _ = loop.communicate(timeout=seconds + 60)
        cpu1, t1 = _cpu_s(dash.pid), time.monotonic()
        poller.stop_flag.set()
        poller.join(timeout=2)
        for worker in workers:
            worker.stop_flag.set()
            worker.join(timeout=2)
    summary = json.loads(out.decode().strip().splitlines()[-1])
    lat = np.concatenate([np.array(w.latency_ms) for w in workers]) if workers else np.zeros(0)
    span = t1 - t0
    return {
        "clients": clients,
        "loop_lateness_p99_us": summary["lateness_us"]["p99"],
        "loop_overruns": summary["overruns"], "loop_ticks": summary["ticks"],
        "loop_rate_hz": summary["rate_hz"], "dashboard_reported": poller.summary(),
        "dashboard_cpu_percent": 100.0 * (cpu1 - cpu0) / span,
        "bytes_per_s_per_client": [w.bytes / span for w in workers],
        "tick_to_client_ms": ({"p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
                               "n": int(lat.size)} if lat.size else None),
        "client_errors": [w.error for w in workers if w.error],
        "dashboard_sigterm": stop,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--clients", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="a smoke run: 2 s phases, one client")
    args = parser.parse_args()
    warmup_s, grace_s = 1.0, 10.0
    if args.quick:
        args.seconds, args.clients, warmup_s, grace_s = min(args.seconds, 1.5), min(args.clients, 1), 0.3, 1.0
    runtime = tempfile.mkdtemp(prefix="pc-bench-")
    env = {**os.environ, "PROSTHESIS_OPERATOR_TOKEN": TOKEN, "PROSTHESIS_RUNTIME_DIR": runtime}
    phases = []
    # baseline, loaded, baseline again (the spread of the two is this machine's noise);
    # the quick smoke run skips the second baseline
    for clients in (0, args.clients) if args.quick else (0, args.clients, 0):
        name = f"dl{uuid.uuid4().hex[:8]}"
        phases.append(_phase(args.seconds, clients, name, _free_port(), env, warmup_s, grace_s))
    loaded = phases[1]
    baseline_p99 = [ph["loop_lateness_p99_us"] for ph in phases if ph["clients"] == 0]
    result = {
        "benchmark": "dashboard_load", "quick": args.quick, "rate_hz": 1000, "seconds_per_phase": args.seconds,
        "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
        "phases": phases,
        "baseline_lateness_p99_us": baseline_p99,
        "loaded_lateness_p99_us": loaded["loop_lateness_p99_us"],
        "p99_ratio_loaded_to_baseline_mean": loaded["loop_lateness_p99_us"] / max(1e-9, float(np.mean(baseline_p99))),
        "p99_within_baseline_spread": min(baseline_p99) * 0.5 <= loaded["loop_lateness_p99_us"] <= max(baseline_p99) * 2.0,
        "tick_to_client_p95_ms": (loaded["tick_to_client_ms"] or {}).get("p95"),
        "dashboard_loop_rate_hz_p50": loaded["dashboard_reported"]["loop_rate_hz_p50"],
        "loop_rate_hz": loaded["loop_rate_hz"],
        "dashboard_sigterm_killed": [ph["dashboard_sigterm"]["killed"] for ph in phases],
        "target": "loaded p99 within noise of baseline; tick-to-client p95 <= 100 ms",
    }
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
