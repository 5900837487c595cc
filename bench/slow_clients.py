"""How long the release server lets slow or silent HTTP clients hold a connection (default flags).

    python bench/slow_clients.py            # ~40 s, writes bench/results/slow_clients.json
    python bench/slow_clients.py -- --header-timeout-ms 1000   # flags after -- go to `detarnet serve`

Each case opens one connection and measures, from its first byte, when the server answers or
closes it: headers trickled a byte a second, a connection that sends nothing, an idle keep-alive
connection after one answer, a body declared and never sent, a body trickled a byte a second.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import ROOT, Server

LIMIT_S = 30.0
HEADERS = (
    b"POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 64\r\n\r\n"
)


def until_answer(sock: socket.socket, started: float, trickle: bytes = b"") -> dict:
    """Sends `trickle` a byte a second (if any) while waiting; the first answer line or the close."""
    sock.settimeout(1.0)
    sent = 0
    while time.perf_counter() - started < LIMIT_S:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            if sent < len(trickle):
                try:
                    sock.sendall(trickle[sent : sent + 1])
                except OSError:
                    return {
                        "seconds": round(time.perf_counter() - started, 2),
                        "answer": "closed while sending",
                    }
                sent += 1
            continue
        except OSError:
            data = b""
        line = data.split(b"\r\n", 1)[0].decode(errors="replace") if data else "closed"
        return {"seconds": round(time.perf_counter() - started, 2), "answer": line, "bytes_sent": sent}
    return {"seconds": None, "answer": f"still open after {LIMIT_S} s"}


def case(port: int, first: bytes, trickle: bytes = b"", after_answer: bool = False) -> dict:
    with socket.create_connection(("127.0.0.1", port)) as sock:
        if after_answer:
            sock.sendall(b"GET /health HTTP/1.1\r\nhost: x\r\n\r\n")
            sock.recv(4096)
        started = time.perf_counter()
        if first:
            sock.sendall(first)
        return until_answer(sock, started, trickle)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "slow_clients.json")
    ap.add_argument("serve_flags", nargs=argparse.REMAINDER, help="after --: flags for `detarnet serve`")
    args = ap.parse_args()
    flags = [f for f in args.serve_flags if f != "--"]
    with Server(flags) as server:
        cases = {
            "headers trickled 1 byte/s": lambda: case(server.http, HEADERS[:1], HEADERS[1:]),
            "nothing sent": lambda: case(server.http, b""),
            "idle keep-alive after an answer": lambda: case(server.http, b"", after_answer=True),
            "body declared, never sent": lambda: case(server.http, HEADERS),
            "body trickled 1 byte/s": lambda: case(server.http, HEADERS, b"x" * 64),
        }
        results = {}
        for name, run in cases.items():
            results[name] = run()
            print(f"{name:34s} {results[name]}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"serve_flags": flags, "cases": results}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
