"""How long the release server lets slow or silent clients hold a connection (default flags).

    python bench/slow_clients.py            # ~100 s, writes bench/results/slow_clients.json
    python bench/slow_clients.py -- --header-timeout-ms 1000   # flags after -- go to `detarnet serve`

Each case opens one connection and measures, from its first byte, when the server answers or
closes it. HTTP: headers trickled a byte a second, a connection that sends nothing, an idle
keep-alive connection after one answer, a body declared and never sent and one trickled a byte
a second, on `/register` and on `/register/clouds`. gRPC (HTTP/2 frames written by hand): a
connection that sends nothing, one that sends its preface and then nothing, a `Register` call
whose message never comes, and a `RegisterClouds` call whose message is trickled a byte a second.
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


def headers(path: str) -> bytes:
    return (
        f"POST {path} HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 64\r\n\r\n"
    ).encode()


HEADERS = headers("/register")
PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"


def frame(kind: int, flags: int, stream: int, payload: bytes = b"") -> bytes:
    """One HTTP/2 frame: 24-bit length, type, flags, stream id."""
    return len(payload).to_bytes(3, "big") + bytes([kind, flags]) + stream.to_bytes(4, "big") + payload


def literal(name: bytes, value: bytes) -> bytes:
    """An HPACK header field, literal without indexing, new name, no Huffman coding."""
    return b"\x00" + bytes([len(name)]) + name + bytes([len(value)]) + value


def grpc_call(method: str) -> bytes:
    """Preface, empty SETTINGS, and HEADERS (END_HEADERS, not END_STREAM) opening a call on
    stream 1; its message is not sent."""
    fields = b"".join(
        literal(n, v)
        for n, v in [
            (b":method", b"POST"),
            (b":scheme", b"http"),
            (b":path", f"/detarnet.v1.Registration/{method}".encode()),
            (b":authority", b"x"),
            (b"content-type", b"application/grpc"),
            (b"te", b"trailers"),
        ]
    )
    return PREFACE + frame(4, 0, 0) + frame(1, 4, 1, fields)


def grpc_message_trickle(length: int = 64) -> bytes:
    """A gRPC message's 5-byte prefix (uncompressed, `length` bytes) and `length` bytes after
    it, each as its own DATA frame on stream 1, for `until_answer` to send one a second."""
    message = b"\x00" + length.to_bytes(4, "big") + b"\x00" * length
    return b"".join(frame(0, 0, 1, message[i : i + 1]) for i in range(len(message)))


def until_answer(sock: socket.socket, started: float, trickle: bytes = b"", step: int = 1) -> dict:
    """Sends `trickle` `step` bytes a second (if any) while waiting; the first answer line (for
    HTTP/2, the first frame's type) or the close."""
    sock.settimeout(1.0)
    sent = 0
    while time.perf_counter() - started < LIMIT_S:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            if sent < len(trickle):
                try:
                    sock.sendall(trickle[sent : sent + step])
                except OSError:
                    return {
                        "seconds": round(time.perf_counter() - started, 2),
                        "answer": "closed while sending",
                    }
                sent += step
            continue
        except OSError:
            data = b""
        line = data.split(b"\r\n", 1)[0].decode(errors="replace") if data else "closed"
        if data[:3] != b"HTT" and len(data) >= 9:  # HTTP/2: name the frames that came
            line = "http/2 frames: " + " ".join(h2_frame_names(data))
        return {"seconds": round(time.perf_counter() - started, 2), "answer": line, "bytes_sent": sent}
    return {"seconds": None, "answer": f"still open after {LIMIT_S} s"}


H2_FRAMES = {
    0: "DATA",
    1: "HEADERS",
    3: "RST_STREAM",
    4: "SETTINGS",
    6: "PING",
    7: "GOAWAY",
    8: "WINDOW_UPDATE",
}


def h2_frame_names(data: bytes) -> list[str]:
    names, at = [], 0
    while at + 9 <= len(data):
        length = int.from_bytes(data[at : at + 3], "big")
        names.append(H2_FRAMES.get(data[at + 3], str(data[at + 3])))
        at += 9 + length
    return names


def h2_case(port: int, first: bytes, trickle: bytes = b"", step: int = 1) -> dict:
    """As `case`, on a gRPC port: after `first`, frames the server sends as part of the
    connection set-up (SETTINGS and their acks, WINDOW_UPDATE) are not an answer; the call's
    answer (HEADERS, RST_STREAM) or GOAWAY or the close is."""
    with socket.create_connection(("127.0.0.1", port)) as sock:
        started = time.perf_counter()
        if first:
            sock.sendall(first)
        while True:
            found = until_answer(sock, started, trickle, step)
            names = found["answer"].removeprefix("http/2 frames: ").split()
            if not found["answer"].startswith("http/2 frames: ") or set(names) - {
                "SETTINGS",
                "WINDOW_UPDATE",
                "PING",
            }:
                return found
            trickle = trickle[found.get("bytes_sent", 0) :]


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
            "clouds body declared, never sent": lambda: case(server.http, headers("/register/clouds")),
            "clouds body trickled 1 byte/s": lambda: case(
                server.http, headers("/register/clouds"), b"x" * 64
            ),
            "gRPC: nothing sent": lambda: h2_case(server.grpc, b""),
            "gRPC: preface, then nothing": lambda: h2_case(server.grpc, PREFACE + frame(4, 0, 0)),
            "gRPC: Register, message never sent": lambda: h2_case(server.grpc, grpc_call("Register")),
            "gRPC: RegisterClouds, message trickled 1 frame/s": lambda: h2_case(
                server.grpc, grpc_call("RegisterClouds"), grpc_message_trickle(), step=10
            ),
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
