"""E-stop latency: dashboard POST /api/estop to the first tick whose written torque is zero.

A real run (bench-stand HAL, real-time scheduler, the dashboard process) is started with
``prosthesis run``; this process POSTs e-stops over HTTP, reads the tick ring and finds the
first tick with the e-stop latched and zero torque on every joint, stamped at publish
(``wall_ns``). Each e-stop is reset and the torque left to return before the next. Twice:
idle, and while a local process floods the command mailbox with marks (the kernel's
datagram queue kept full). Same-run baseline: the same measurement with the e-stop sent
straight to the loop's e-stop socket (no HTTP, no dashboard), so the dashboard's own share
is visible. Target (issue 11): p99 <= one tick + 5 ms in both cases.

Prints one JSON object: {"p99_ms": {"idle", "flooded"}, "p50_ms": {...}, "baseline_p99_ms":
{...}, "period_ms", "target_ms", "n", "refused", "flood_sent", "flood_refused"}.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from framework.telemetry import MailboxClient, MailboxError, TelemetryReader  # noqa: E402

TOKEN = "bench-estop-token"
RATE_HZ = 500.0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def write_config(path: Path, name: str, port: int) -> None:
    import hashlib

    data = {
        "device": str(REPO / "configs/devices/ampro3.yaml"),
        "subject": str(REPO / "configs/subjects/subject1.yaml"),
        "hal": {"mode": "standin"},
        "controllers": {
            "knee": {"type": "joint_pd", "params": {"kp_nm_rad": 40.0, "kd_nm_s_rad": 2.0, "setpoint_rad": 0.5,
                                                    "amplitude_rad": 0.3, "frequency_hz": 0.5}},
            "ankle": {"type": "joint_pd", "params": {"kp_nm_rad": 60.0, "kd_nm_s_rad": 2.0, "setpoint_rad": 0.2}},
        },
        "scheduler": {"rate_hz": RATE_HZ, "realtime": True},
        "safety": {"estop_mode": "zero_torque", "restart_ramp_s": 0.0},
        "telemetry": {"name": name},
        "dashboard": {"enabled": True, "port": port, "publish_hz": 10.0,
                      "users": [{"name": "bench", "role": "operator",
                                 "token_sha256": hashlib.sha256(TOKEN.encode()).hexdigest()}]},
    }
    path.write_text(yaml.safe_dump(data))


class TickWatch:
    """Reads the tick ring and answers 'first tick after t with this condition'."""

    def __init__(self, name: str) -> None:
        deadline = time.monotonic() + 60
        while True:
            try:
                self.reader = TelemetryReader(name)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self.next_seq = max(0, self.reader.ticks.write_seq - 1)

    def first(self, after_ns: int, estop: bool, timeout_s: float = 10.0) -> np.ndarray:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            result = self.reader.ticks.read(self.next_seq)
            self.next_seq = result.next_seq
            for rec in result.records:
                if int(rec["wall_ns"]) < after_ns or bool(rec["estop"]) != estop:
                    continue
                zero = bool(np.all(rec["torque_cmd_nm"] == 0.0))
                if (estop and zero) or (not estop and not zero):
                    return rec
            time.sleep(0.0002)
        raise TimeoutError("the loop did not show the expected tick")


def measure(send: Any, reset: Any, watch: TickWatch, n: int) -> tuple[list[float], int]:
    latencies: list[float] = []
    refused = 0
    rng = np.random.default_rng(1)
    for _ in range(n):
        time.sleep(float(rng.uniform(0.005, 0.02)))  # land anywhere in the tick period
        t_post = time.time_ns()
        if not send():
            refused += 1
            continue
        rec = watch.first(t_post, estop=True)
        latencies.append((int(rec["wall_ns"]) - t_post) / 1e6)
        reset()
        watch.first(time.time_ns(), estop=False)
    return latencies, refused


def run(n: int, duration_s: float) -> dict[str, Any]:
    name = f"bench_estop_{os.getpid()}"
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        config = Path(tmp) / "estop.yaml"
        write_config(config, name, port)
        proc = subprocess.Popen([sys.executable, "-m", "framework.cli", "run", str(config), "--duration",
                                 str(duration_s)], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            return _measure_all(name, port, n, proc)
        finally:
            proc.terminate()
            proc.wait(30)


def _measure_all(name: str, port: int, n: int, proc: subprocess.Popen[bytes]) -> dict[str, Any]:
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=10.0)
    deadline = time.monotonic() + 60
    while True:
        try:
            if client.get("/api/state").json()["loop"]["status"] == "live":
                break
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        if time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError("the run or its dashboard did not come up")
        time.sleep(0.1)
    watch = TickWatch(name)
    mailbox = MailboxClient(name)

    def http_estop() -> bool:
        return client.post("/api/estop").status_code < 300

    def http_reset() -> None:
        # a reset shares the (flooded) command queue: only the e-stop has its own path
        deadline = time.monotonic() + 10.0
        while (response := client.post("/api/estop/reset")).status_code >= 300:
            if time.monotonic() > deadline:
                raise RuntimeError(f"reset refused: {response.status_code} {response.text}")
            time.sleep(0.01)

    def direct_estop() -> bool:
        try:
            mailbox.send("estop", who="bench", reason="bench")
            return True
        except MailboxError:
            return False

    def direct_reset() -> None:
        deadline = time.monotonic() + 10.0
        while True:
            try:
                mailbox.send("reset", who="bench")
                return
            except MailboxError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.01)

    results: dict[str, Any] = {"p99_ms": {}, "p50_ms": {}, "baseline_p99_ms": {}, "refused": {}}
    flood = {"sent": 0, "refused": 0}
    for case in ("idle", "flooded"):
        stop = threading.Event()
        flooders: list[threading.Thread] = []
        if case == "flooded":
            def hammer(stop: threading.Event = stop) -> None:
                spam = MailboxClient(name, retry_s=0.0)
                while not stop.is_set():
                    try:
                        spam.send("mark", who="flood", note="x")
                        flood["sent"] += 1
                    except MailboxError:
                        flood["refused"] += 1
                        stop.wait(0.0002)
            flooders = [threading.Thread(target=hammer, daemon=True) for _ in range(4)]
            for thread in flooders:
                thread.start()
        try:
            http, refused = measure(http_estop, http_reset, watch, n)
            direct, _ = measure(direct_estop, direct_reset, watch, n)
        finally:
            stop.set()
            for thread in flooders:
                thread.join(5)
        results["p99_ms"][case] = float(np.percentile(http, 99)) if http else None
        results["p50_ms"][case] = float(np.percentile(http, 50)) if http else None
        results["baseline_p99_ms"][case] = float(np.percentile(direct, 99)) if direct else None
        results["refused"][case] = refused
    period_ms = 1e3 / RATE_HZ
    results.update({"period_ms": period_ms, "target_ms": period_ms + 5.0, "n": n,
                    "flood_sent": flood["sent"], "flood_refused": flood["refused"],
                    "met": all(v is not None and v <= period_ms + 5.0 for v in results["p99_ms"].values())})
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="15 e-stops per case (under 15 s)")
    parser.add_argument("--n", type=int, default=200, help="e-stops per case")
    args = parser.parse_args()
    n = 12 if args.quick else args.n
    print(json.dumps(run(n, duration_s=60.0 if args.quick else 600.0)))


if __name__ == "__main__":
    main()
