"""A hostile client's probes on the release server, one row of BENCHMARKS.md "Hostile clients"
each (default flags unless the row says otherwise; a fresh server per row, so peak RSS is the
row's own).

    python bench/hostile.py 1 2 3 4 5 6 7 8     # every row, ~2 min; writes bench/results/hostile.json
    python bench/hostile.py 5                   # one row

1. 512 TCP connections to the gRPC port that never send a byte: /health, /ready and a
   /register meanwhile; when the server closes the silent sockets.
2. a 1 MiB `binary_compressed` PCD whose LZF stream would inflate 88x, as a form file.
3. two concurrent forms of 100k tiny parts each, /health timed meanwhile.
4. 4 sockets declaring `Content-Length: 16777216` on /register and sending nothing, re-opened
   every 0.5 s, beside one closed-loop /register client: how many of its requests are shed.
5. one clouds request with two 1M-point NPY clouds (22.9 MiB form): its answer and cost, and a
   /register sent 2 s into it (HTTP JSON; then gRPC Register).
6. a 32 MiB PLY with `uchar` x/y/z (11M points); a 30.5 MiB JSON clouds body with an unknown
   field first.
7. `detarnet register /dev/zero B`; a FIFO with no writer (each given 20 s).
8. the operator and wire odds: `1e400`, a bad variant card, a default card without
   `onnx_sha256` or `golden`, `voxel_size_m: 0`, `--model-dir /etc/passwd`,
   `Expect: 100-continue` over the limit, `--max-candidates 0`.

Memory is the server's VmHWM (peak RSS) growth from ready to the end of the row.
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import os
import select
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import BIN, ROOT, Server, proc_kib
from wire import JSON, PROTOBUF, body, grpc_client, http_client

PAIR = body(256, JSON)


def mib(kib: int) -> float:
    return round(kib / 1024, 1)


def request(port: int, method: str, path: str, payload: bytes | None = None, headers=None, timeout=60):
    """(status, milliseconds, first 160 characters of the answer); status None if it failed."""
    t0 = time.perf_counter()
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.request(method, path, body=payload, headers=headers or {})
        resp = conn.getresponse()
        text = resp.read()[:160].decode(errors="replace")
        return resp.status, round(1e3 * (time.perf_counter() - t0)), text
    except (OSError, http.client.HTTPException) as e:
        return None, round(1e3 * (time.perf_counter() - t0)), type(e).__name__
    finally:
        conn.close()


def form(parts: list[tuple[str, str | None, bytes]]) -> tuple[str, bytes]:
    """A multipart/form-data body of (name, file name, data) parts and its content type."""
    boundary = "hostile-boundary-7f3a"
    out = io.BytesIO()
    for name, file_name, data in parts:
        disposition = f'form-data; name="{name}"' + (f'; filename="{file_name}"' if file_name else "")
        out.write(f"--{boundary}\r\ncontent-disposition: {disposition}\r\n\r\n".encode())
        out.write(data + b"\r\n")
    out.write(f"--{boundary}--\r\n".encode())
    return f"multipart/form-data; boundary={boundary}", out.getvalue()


def npy_f32(points: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, points.astype("<f4"))
    return buf.getvalue()


def with_server(flags: list[str], probe) -> dict:
    with Server(flags) as server:
        server.hwm_at_ready = proc_kib(server.pid, "VmHWM")
        result = probe(server)
        result["rss_growth_mib"] = mib(proc_kib(server.pid, "VmHWM") - server.hwm_at_ready)
    return result


def row1(server: Server) -> dict:
    socks = []
    for _ in range(512):
        try:
            socks.append(socket.create_connection(("127.0.0.1", server.grpc), timeout=5))
        except OSError:
            break
    opened = time.perf_counter()
    time.sleep(0.5)
    during = {
        "health": request(server.http, "GET", "/health")[:2],
        "ready": request(server.http, "GET", "/ready")[:2],
        "register": request(server.http, "POST", "/register", PAIR, {"Content-Type": JSON}),
    }
    # A socket is closed when it reads end-of-file or an error (the server may send its
    # HTTP/2 SETTINGS first, which is no close).
    closed_at = []
    open_socks = set(socks)
    while open_socks and time.perf_counter() - opened < 30:
        readable, _, _ = select.select(list(open_socks), [], [], 1.0)
        for s in readable:
            try:
                data = s.recv(65536)
            except OSError:
                data = b""
            if not data:
                closed_at.append(time.perf_counter() - opened)
                open_socks.discard(s)
    for s in socks:
        s.close()
    return {
        "silent_connections": len(socks),
        "during": during,
        "silent_closed_after_s": [round(min(closed_at), 1), round(max(closed_at), 1)] if closed_at else None,
        "still_open_after_30_s": len(open_socks),
        "after": request(server.http, "POST", "/register", PAIR, {"Content-Type": JSON})[:2],
    }


def lzf_zeros(length: int) -> bytes:
    """LZF that inflates to `length` zero bytes, 88 to 3 at best: one literal zero, then
    back-references at distance 1 of 264 bytes each, the last one shorter."""
    out = bytearray([0, 0])
    left = length - 1
    while left > 0:
        run = min(left, 264)
        if run <= 2:
            out += bytes([run - 1]) + bytes(run)
        elif run <= 8:
            out += bytes([(run - 2) << 5, 0])
        else:
            out += bytes([0xE0, run - 9, 0])
        left -= run
    return bytes(out)


def compressed_pcd(points: int) -> bytes:
    """A `binary_compressed` PCD of `points` x y z float32 points at the origin (`lzf_zeros`)."""
    lzf = lzf_zeros(12 * points)
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA binary_compressed\n"
    ).encode()
    return header + struct.pack("<II", len(lzf), 12 * points) + lzf


def row2(server: Server) -> dict:
    small = npy_f32(np.random.default_rng(0).uniform(0, 4, size=(1000, 3)))
    out = {}
    for what, pcd in [
        ("1 MiB stream, 88x (7.7M points)", compressed_pcd((((1 << 20) - 2) // 3 * 264) // 12)),
        ("1M points (the limit) from 133 KiB", compressed_pcd(1_000_000)),
    ]:
        ctype, data = form([("source", "bomb.pcd", pcd), ("target", "t.npy", small)])
        status, ms, text = request(server.http, "POST", "/register/clouds", data, {"Content-Type": ctype})
        out[what] = {"body_kib": len(data) // 1024, "status": status, "ms": ms, "answer": text[:120]}
        out[what]["rss_growth_so_far_mib"] = mib(proc_kib(server.pid, "VmHWM") - server.hwm_at_ready)
    return out


def row3(server: Server) -> dict:
    ctype, data = form([(f"p{i}", None, b"x") for i in range(100_000)])
    answers = []

    def send() -> None:
        answers.append(request(server.http, "POST", "/register/clouds", data, {"Content-Type": ctype})[:3])

    senders = [threading.Thread(target=send) for _ in range(2)]
    for t in senders:
        t.start()
    health = []
    while any(t.is_alive() for t in senders):
        health.append(request(server.http, "GET", "/health", timeout=20)[1])
        time.sleep(0.01)
    for t in senders:
        t.join()
    return {
        "body_mib": round(len(data) / 2**20, 2),
        "answers": answers,
        "health_ms_max": max(health) if health else None,
        "health_probes": len(health),
    }


def row4(server: Server, seconds: float = 10.0) -> dict:
    stop = threading.Event()
    header = (
        b"POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
        b"content-length: 16777216\r\n\r\n"
    )

    def stall() -> None:
        while not stop.is_set():
            socks = []
            for _ in range(4):
                s = socket.create_connection(("127.0.0.1", server.http))
                s.sendall(header)
                socks.append(s)
            stop.wait(0.5)
            for s in socks:
                s.close()

    staller = threading.Thread(target=stall)
    staller.start()
    time.sleep(0.5)
    counts: dict[str, int] = {}
    latencies = []
    call = http_client(server.http, PAIR)
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        outcome, ms, _ = call()
        counts[outcome] = counts.get(outcome, 0) + 1
        latencies.append(ms)
    stop.set()
    staller.join()
    latencies.sort()
    return {"seconds": seconds, "outcomes": counts, "p50_ms": round(latencies[len(latencies) // 2], 1)}


def row5(server: Server) -> dict:
    rng = np.random.default_rng(29)
    cloud = npy_f32(rng.uniform(0, 20, size=(1_000_000, 3)))
    ctype, data = form([("source", "s.npy", cloud), ("target", "t.npy", cloud)])
    big: dict = {}

    def send() -> None:
        status, ms, text = request(server.http, "POST", "/register/clouds", data, {"Content-Type": ctype})
        big.update(status=status, ms=ms, answer=text[:80])

    grpc_pair = grpc_client(server.grpc, body(256, PROTOBUF))
    grpc_pair()  # the channel connected before the clouds request, as a client's would be
    sender = threading.Thread(target=send)
    sender.start()
    time.sleep(2.0)
    pairs = {"http_json": request(server.http, "POST", "/register", PAIR, {"Content-Type": JSON})[:2]}
    outcome, ms, _ = grpc_pair()
    pairs["grpc"] = (outcome, round(ms))
    pairs["clouds_still_running"] = sender.is_alive()
    sender.join()
    return {"body_mib": round(len(data) / 2**20, 1), "clouds": big, "pair_during": pairs}


def row6(server: Server) -> dict:
    points = (32 * 2**20 - 200) // 3
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {points}\n"
        "property uchar x\nproperty uchar y\nproperty uchar z\nend_header\n"
    ).encode()
    ply = header + bytes(3 * points)
    small = npy_f32(np.random.default_rng(0).uniform(0, 4, size=(1000, 3)))
    ctype, data = form([("source", "s.ply", ply[: 32 * 2**20 - 20_000]), ("target", "t.npy", small)])
    out = {"ply": request(server.http, "POST", "/register/clouds", data, {"Content-Type": ctype})[:3]}
    out["ply_body_mib"] = round(len(data) / 2**20, 2)
    out["ply_rss_growth_mib"] = mib(proc_kib(server.pid, "VmHWM") - server.hwm_at_ready)
    rows = b",".join([b"[0.123456,0.123456,0.123456]"] * ((int(30.5 * 2**20) - 64) // 29))
    clouds = b'{"unknown": [' + rows + b'], "source": [], "target": []}'
    out["json"] = request(server.http, "POST", "/register/clouds", clouds, {"Content-Type": JSON})[:3]
    out["json_body_mib"] = round(len(clouds) / 2**20, 2)
    return out


def run_cli(args: list[str], timeout: float = 20.0) -> dict:
    t0 = time.perf_counter()
    try:
        done = subprocess.run([str(BIN), *args], check=False, capture_output=True, timeout=timeout, text=True)
    except subprocess.TimeoutExpired:
        return {"exit": None, "seconds": timeout, "stderr": f"still running after {timeout} s"}
    line = next((x for x in done.stderr.splitlines() if x.strip()), "")
    return {"exit": done.returncode, "seconds": round(time.perf_counter() - t0, 2), "stderr": line[-200:]}


def row7() -> dict:
    tmp = Path(tempfile.mkdtemp())
    try:
        cloud = tmp / "b.npy"
        cloud.write_bytes(npy_f32(np.random.default_rng(0).uniform(0, 4, size=(1000, 3))))
        fifo = tmp / "fifo.ply"
        os.mkfifo(fifo)
        return {
            "/dev/zero": run_cli(["register", "/dev/zero", str(cloud)]),
            "fifo without a writer": run_cli(["register", str(fifo), str(cloud)]),
        }
    finally:
        shutil.rmtree(tmp)


def serve_exit(flags: list[str], model_dir: Path | str = ROOT / "model", timeout: float = 60) -> dict:
    """Starts the server with `flags`; (exit status, first error line) if it refuses, else
    the models it serves."""
    args = ["serve", "--http", "127.0.0.1:0", "--grpc", "127.0.0.1:0", "--log-format", "json"]
    args += ["--model-dir", str(model_dir), *flags]
    proc = subprocess.Popen([str(BIN), *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    t0 = time.perf_counter()
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line.rstrip())
        if "ready" in line or time.perf_counter() - t0 > timeout:
            break
    if proc.poll() is None and any("ready" in x for x in lines):
        proc.terminate()
        proc.wait()
        logged = [json.loads(x)["fields"] for x in lines if x.startswith("{")]
        left_out = [f.get("error", "") for f in logged if f.get("message") == "model left out"]
        return {"started": True, "left_out": left_out}
    proc.wait()
    message = next(
        (x for x in lines if "error" in x or x.startswith("detarnet:")), lines[-1] if lines else ""
    )
    return {"started": False, "exit": proc.returncode, "message": message[-200:]}


def model_dir_with(edit_default=None, variant=None) -> Path:
    """A copy of the shipped default model (its card's golden pair made absolute), its card
    edited by `edit_default`; with `variant`, a second copy named "variant" whose card gets it."""
    tmp = Path(tempfile.mkdtemp())
    name = "detarnet-indoor-small"
    card = json.loads((ROOT / "model" / f"{name}.json").read_text())
    card["golden"] = str(ROOT / "model" / card["golden"])
    for stem, edit in [(name, edit_default), ("variant", variant)]:
        if stem == "variant" and variant is None:
            continue
        shutil.copy(ROOT / "model" / f"{name}.onnx", tmp / f"{stem}.onnx")
        c = dict(card, name=stem)
        if edit:
            edit(c)
        (tmp / f"{stem}.json").write_text(json.dumps(c))
    return tmp


def row8() -> dict:
    out = {}
    with Server([]) as server:
        text = b'{"correspondences": [[1e400, 0, 0, 0, 0, 0]]}'
        out["1e400"] = request(server.http, "POST", "/register", text, {"Content-Type": JSON})[:3:2]
        sock = socket.create_connection(("127.0.0.1", server.http))
        t0 = time.perf_counter()
        sock.sendall(
            b"POST /register HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
            b"content-length: 999999999\r\nexpect: 100-continue\r\n\r\n"
        )
        sock.settimeout(15)
        first = sock.recv(4096).split(b"\r\n", 1)[0].decode()
        out["expect_100_continue_over_limit"] = [first, round(1e3 * (time.perf_counter() - t0))]
        sock.close()

    def drop(field):
        return lambda c: c.pop(field)

    cases = {
        "bad variant card (voxel_size_m 0)": model_dir_with(variant=lambda c: c.update(voxel_size_m=0)),
        "default card without onnx_sha256": model_dir_with(drop("onnx_sha256")),
        "default card without golden": model_dir_with(drop("golden")),
        "variant card without golden": model_dir_with(variant=drop("golden")),
        "default card voxel_size_m 0": model_dir_with(lambda c: c.update(voxel_size_m=0)),
    }
    for what, directory in cases.items():
        try:
            out[what] = serve_exit(["--default-model", "detarnet-indoor-small"], directory)
        finally:
            shutil.rmtree(directory)
    out["--model-dir /etc/passwd"] = serve_exit([], "/etc/passwd")
    out["--max-candidates 0"] = serve_exit(["--max-candidates", "0"])
    return out


ROWS = {
    "1": lambda: with_server([], row1),
    "2": lambda: with_server([], row2),
    "3": lambda: with_server([], row3),
    "4": lambda: with_server([], row4),
    "5": lambda: with_server([], row5),
    "6": lambda: with_server([], row6),
    "7": row7,
    "8": row8,
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("rows", nargs="*", help=f"rows to run, of {' '.join(ROWS)} (default every one)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "hostile.json")
    args = ap.parse_args()
    if unknown := set(args.rows) - set(ROWS):
        ap.error(f"no row {', '.join(sorted(unknown))}")
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    for row in args.rows or list(ROWS):
        results[row] = ROWS[row]()
        print(row, json.dumps(results[row]), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(sorted(results.items())), indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
