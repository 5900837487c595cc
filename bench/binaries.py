"""A/B of two detarnet binaries under the same short HTTP load, e.g. the generic release build
against one built for this CPU (docker/README.md, "`-C target-cpu=native`"):

    RUSTFLAGS="-C target-cpu=native" CARGO_TARGET_DIR=/tmp/native cargo build --release --locked
    python bench/binaries.py target/release/detarnet /tmp/native/release/detarnet --rounds 4

A build whose cards differ (a new verifier feature) is compared with the one before it on that
commit's model directory: `git archive OLD model | tar -x -C /tmp/old`, then `--a-model-dir
/tmp/old/model`.

Each round starts each binary in turn (alternating which goes first), sends `--requests` golden-
pair registrations (JSON, N = 2560) from each of `--clients` keep-alive clients, and stops it.
Prints throughput, median latency and the server's own mean stage times: the Rust side
(decode + solve) against onnxruntime's inference.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import ROOT, Server, server_means_ms, stage_totals
from wire import JSON, body, http_client


def run(binary: Path, model_dir: Path, requests: int, clients: int, payload: bytes) -> dict:
    with Server(binary=binary, model_dir=model_dir) as server:
        latencies, lock = [], threading.Lock()

        def worker() -> None:
            call = http_client(server.http, payload)
            for _ in range(requests):
                outcome, ms, _ = call()
                if outcome != "ok":
                    raise RuntimeError(f"{binary}: a request ended {outcome}")
                with lock:
                    latencies.append(ms)

        before = stage_totals(server.http)
        threads = [threading.Thread(target=worker) for _ in range(clients)]
        start = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - start
        means = server_means_ms(before, stage_totals(server.http))
    if len(latencies) != requests * clients:
        raise RuntimeError(f"{binary}: {len(latencies)} of {requests * clients} requests answered")
    return {
        "rps": len(latencies) / wall,
        "p50_ms": statistics.median(latencies),
        "rust_ms": means["decode"] + means["solve"],
        "inference_ms": means["inference"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="the first binary (reported as A)")
    ap.add_argument("b", type=Path, help="the second binary (B)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--requests", type=int, default=150, help="per client and round")
    ap.add_argument("--clients", type=int, default=2)
    ap.add_argument("--n", type=int, default=2560)
    ap.add_argument(
        "--a-model-dir",
        type=Path,
        default=ROOT / "model",
        help="A's model directory, where the cards changed between the builds (`git archive OLD model`)",
    )
    args = ap.parse_args()
    payload = body(args.n, JSON)
    results = {"A": [], "B": []}
    for round_ in range(args.rounds):
        order = [("A", args.a, args.a_model_dir), ("B", args.b, ROOT / "model")]
        for name, binary, model_dir in order if round_ % 2 == 0 else order[::-1]:
            r = run(binary, model_dir, args.requests, args.clients, payload)
            results[name].append(r)
            print(
                f"{name} round {round_}: {r['rps']:.1f} req/s, p50 {r['p50_ms']:.2f} ms, "
                f"Rust side (decode + solve) {r['rust_ms']:.3f} ms, inference {r['inference_ms']:.1f} ms",
                flush=True,
            )
    for name, rs in results.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        print(
            f"{name} median of {len(rs)} rounds: {med['rps']:.1f} req/s, p50 {med['p50_ms']:.2f} ms, "
            f"Rust side {med['rust_ms']:.3f} ms, inference {med['inference_ms']:.1f} ms"
        )


if __name__ == "__main__":
    main()
