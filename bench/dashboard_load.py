"""Dashboard load: does serving clients disturb the 1 kHz control loop?

Runs the real loop (``prosthesis run configs/bench_stand.yaml`` at 1 kHz,
real time) with the dashboard as a separate process, three times: 0 clients
(baseline), 3 headless ``/ws/telemetry`` clients, 0 clients again (so the
noise of this machine shows as the spread of the two baselines). Prints one
JSON object: loop lateness p99 and overruns per phase, the dashboard's CPU,
bytes/s per client, and tick-to-client latency p50/p95 (client receive time
minus the tick's ``wall_ns``).

    .venv/bin/python bench/dashboard_load.py [--seconds 8] [--clients 3]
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
def _dashboard(overrides: list[str], env: dict[str, str]) -> Iterator[subprocess.Popen[bytes]]:
    argv = [sys.executable, "-m", "dashboard", str(REPO / "configs/bench_stand.yaml"),
            "--log-level", "WARNING"]
    for item in overrides:
        argv += ["--set", item]
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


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


def _phase(seconds: float, clients: int, name: str, port: int, env: dict[str, str]) -> dict[str, Any]:
    loop_argv = [str(REPO / ".venv/bin/prosthesis"), "run", str(REPO / "configs/bench_stand.yaml"),
                 "--duration", str(seconds), "--json", "--set", f"telemetry.name={name}",
                 "--set", "scheduler.rate_hz=1000", "--set", "dashboard.enabled=false"]
    dash_overrides = [f"telemetry.name={name}", f"dashboard.port={port}", "dashboard.enabled=true"]
    with _dashboard(dash_overrides, env) as dash:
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
        time.sleep(1.0)  # attach, warm up
        workers = [Client(f"ws://127.0.0.1:{port}/ws/telemetry") for _ in range(clients)]
        for worker in workers:
            worker.start()
        cpu0, t0 = _cpu_s(dash.pid), time.monotonic()
        out, _ = loop.communicate(timeout=seconds + 60)
        cpu1, t1 = _cpu_s(dash.pid), time.monotonic()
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
        "dashboard_cpu_percent": 100.0 * (cpu1 - cpu0) / span,
        "bytes_per_s_per_client": [w.bytes / span for w in workers],
        "tick_to_client_ms": ({"p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
                               "n": int(lat.size)} if lat.size else None),
        "client_errors": [w.error for w in workers if w.error],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--clients", type=int, default=3)
    args = parser.parse_args()
    runtime = tempfile.mkdtemp(prefix="pc-bench-")
    env = {**os.environ, "PROSTHESIS_OPERATOR_TOKEN": TOKEN, "PROSTHESIS_RUNTIME_DIR": runtime}
    phases = []
    for clients in (0, args.clients, 0):
        name = f"dl{uuid.uuid4().hex[:8]}"
        phases.append(_phase(args.seconds, clients, name, _free_port(), env))
    base_a, loaded, base_b = phases
    baseline_p99 = [base_a["loop_lateness_p99_us"], base_b["loop_lateness_p99_us"]]
    result = {
        "benchmark": "dashboard_load", "rate_hz": 1000, "seconds_per_phase": args.seconds,
        "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
        "phases": phases,
        "baseline_lateness_p99_us": baseline_p99,
        "loaded_lateness_p99_us": loaded["loop_lateness_p99_us"],
        "p99_ratio_loaded_to_baseline_mean": loaded["loop_lateness_p99_us"] / max(1e-9, float(np.mean(baseline_p99))),
        "p99_within_baseline_spread": min(baseline_p99) * 0.5 <= loaded["loop_lateness_p99_us"] <= max(baseline_p99) * 2.0,
        "tick_to_client_p95_ms": (loaded["tick_to_client_ms"] or {}).get("p95"),
        "target": "loaded p99 within noise of baseline; tick-to-client p95 <= 100 ms",
    }
    sys.stdout.write(json.dumps(result) + "\n")


if __name__ == "__main__":
    main()
