"""Start and stop the release `detarnet serve` on loopback for the bench scripts (stdlib only)."""

from __future__ import annotations

import socket
import subprocess
import time
import urllib.request
from pathlib import Path
from typing import Self

ROOT = Path(__file__).resolve().parent.parent
BIN = ROOT / "target" / "release" / "detarnet"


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
    """`with Server(extra_flags) as s:` -> s.http, s.grpc ports; s.pid; SIGTERM and wait on exit."""

    def __init__(
        self,
        flags: list[str] | None = None,
        model_dir: Path = ROOT / "model",
        log: Path = Path("/tmp/detarnet-bench.log"),
    ):
        self.flags, self.model_dir, self.log = flags or [], model_dir, log
        self.http, self.grpc = free_port(), free_port()

    def __enter__(self) -> Self:
        if not BIN.exists():
            subprocess.run(["cargo", "build", "--release", "--locked"], cwd=ROOT, check=True)
        cmd = [
            str(BIN),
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
