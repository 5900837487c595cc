"""A/B of two detarnet binaries under the same short HTTP load, e.g. the generic release build
against one built with RUSTFLAGS="-C target-cpu=native" (see docker/README.md):

    RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR=/tmp/native cargo build --release --locked
    python3 docker/bench_native.py target/release/detarnet /tmp/native/release/detarnet [ROUNDS]

Each round starts each binary in turn (alternating which goes first), waits for /ready, sends
150 golden-pair registrations from each of 2 keep-alive clients, and stops it. Prints
throughput, median latency and the server's own stage timings (the Rust-side decode + solve
versus onnxruntime's inference). Loopback only, bounded, stops by itself.
"""

import http.client
import json
import os
import statistics
import subprocess
import sys
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
with open(os.path.join(ROOT, "ONNXRUNTIME_VERSION")) as f:
    ORT_VERSION = f.read().strip()
HTTP_PORT, GRPC_PORT = 28431, 28432
with open(os.path.join(ROOT, "tests/golden/detarnet-indoor.json")) as f:
    golden = json.load(f)
body = json.dumps({"correspondences": golden["correspondences"]}).encode()
cache = os.environ.get("DETARNET_CACHE", os.path.expanduser("~/.cache/detarnet"))
env = dict(
    os.environ,
    ORT_DYLIB_PATH=os.path.join(cache, "lib/libonnxruntime.so." + ORT_VERSION),
    DETARNET_MODEL_DIR=os.path.join(ROOT, "model"),
    RUST_LOG="warn",
)


def run(binary, n=150, clients=2):
    p = subprocess.Popen(
        [binary, "serve", "--http", f"127.0.0.1:{HTTP_PORT}", "--grpc", f"127.0.0.1:{GRPC_PORT}"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        for _ in range(200):
            try:
                c = http.client.HTTPConnection("127.0.0.1", HTTP_PORT, timeout=2)
                c.request("GET", "/ready")
                if c.getresponse().status == 200:
                    break
            except OSError:
                pass
            time.sleep(0.05)
        lat, stages, lock = [], [], threading.Lock()

        def worker():
            c = http.client.HTTPConnection("127.0.0.1", HTTP_PORT, timeout=30)
            for _ in range(n):
                t0 = time.perf_counter()
                c.request("POST", "/register", body=body, headers={"Content-Type": "application/json"})
                r = c.getresponse()
                d = json.loads(r.read())
                assert r.status == 200, r.status
                t = d["timing_ms"]
                with lock:
                    lat.append((time.perf_counter() - t0) * 1e3)
                    stages.append((t["decode"] + t["solve"], t["inference"]))

        threads = [threading.Thread(target=worker) for _ in range(clients)]
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
    finally:
        p.terminate()
        p.wait()
    return (
        len(lat) / wall,
        statistics.median(lat),
        statistics.median(s[0] for s in stages),
        statistics.median(s[1] for s in stages),
    )


def main():
    a, b = sys.argv[1], sys.argv[2]
    rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 4
    res = {"generic": [], "native": []}
    for rnd in range(rounds):
        order = [("generic", a), ("native", b)] if rnd % 2 else [("native", b), ("generic", a)]
        for name, binary in order:
            r = run(binary)
            res[name].append(r)
            print(
                f"{name:8s} round {rnd}: {r[0]:.1f} req/s, median latency {r[1]:.2f} ms, "
                f"rust-side (decode+solve) {r[2]:.3f} ms, inference {r[3]:.1f} ms",
                flush=True,
            )
    for name, rs in res.items():
        print(
            f"{name:8s} median of rounds: {statistics.median(r[0] for r in rs):.1f} req/s, "
            f"{statistics.median(r[1] for r in rs):.2f} ms, rust-side {statistics.median(r[2] for r in rs):.3f} ms, "
            f"inference {statistics.median(r[3] for r in rs):.1f} ms"
        )


if __name__ == "__main__":
    main()
