"""The bench suite's one server launcher: `detarnet serve` on free loopback ports, ready before
use, stopped with SIGTERM; and the server's own stage timings from `/metrics` (stdlib only)."""

from __future__ import annotations

import os
import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Self

ROOT = Path(__file__).resolve().parent.parent
# Where `cargo build --release` (bench/all.sh) puts the binary.
BIN = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "detarnet"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def proc_kib(pid: int, field: str) -> int:
    """VmRSS / VmHWM (peak RSS) of a process, in KiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


class Server:
    """`with Server(extra_flags) as s:` -> s.http, s.grpc ports; s.pid; SIGTERM and wait on exit.
    `binary` runs another build of detarnet than the release one (built first if missing)."""

    def __init__(
        self,
        flags: list[str] | None = None,
        model_dir: Path = ROOT / "model",
        log: Path = Path("/tmp/detarnet-bench.log"),
        binary: Path = BIN,
    ):
        self.flags, self.model_dir, self.log, self.binary = flags or [], model_dir, log, binary
        self.http, self.grpc = free_port(), free_port()

    def __enter__(self) -> Self:
        if self.binary == BIN and not BIN.exists():
            subprocess.run(["cargo", "build", "--release", "--locked"], cwd=ROOT, check=True)
        cmd = [
            str(self.binary),
            "serve",
            "--http",
            f"127.0.0.1:{self.http}",
            "--grpc",
            f"127.0.0.1:{self.grpc}",
            "--model-dir",
            str(self.model_dir),
            *self.flags,
        ]
        self.proc = subprocess.Popen(cmd, stdout=self.log.open("w"), stderr=subprocess.STDOUT)
        self.pid = self.proc.pid
        for _ in range(300):  # up to ~60 s for model load and warm-up on a busy machine
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited {self.proc.returncode}, see {self.log}")
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.http}/ready", timeout=2) as r:
                    if r.status == 200:
                        return self
            except OSError:
                pass
            time.sleep(0.2)
        self.proc.kill()
        raise RuntimeError(f"server not ready after 60 s, see {self.log}")

    def __exit__(self, *exc) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


STAGES = ("decode", "queue", "preprocessing", "inference", "solve", "total")


def stage_totals(port: int) -> dict[str, tuple[float, float]]:
    """(sum of seconds, count) per stage of `detarnet_stage_seconds`, as `/metrics` has them now."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    totals = {}
    for stage in STAGES:
        values = []
        for kind in ("sum", "count"):
            prefix = f'detarnet_stage_seconds_{kind}{{stage="{stage}"}} '
            values.append(
                next(
                    (float(line[len(prefix) :]) for line in text.splitlines() if line.startswith(prefix)), 0.0
                )
            )
        totals[stage] = (values[0], values[1])
    return totals


def server_means_ms(before: dict, after: dict) -> dict:
    """The server's mean milliseconds per admitted request and stage between two snapshots."""
    means = {}
    for stage in STAGES:
        seconds, count = (after[stage][i] - before[stage][i] for i in (0, 1))
        means[stage] = round(1e3 * seconds / count, 2) if count else None
    return means
