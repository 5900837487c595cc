"""Loopback load on the release server: HTTP JSON, HTTP protobuf and gRPC, by concurrency and by N.

    python bench/load.py                            # full sweep, ~8 min, writes bench/results/load.json
    python bench/load.py --duration 1 --concurrency 1 8 --sizes 512   # smoke
    python bench/load.py -- --workers 2 --intra-op-threads 1    # flags after -- go to `detarnet serve`

Each point is closed-loop: `c` clients, each with its own keep-alive connection (HTTP) or channel
(gRPC), send back-to-back requests for `--duration` seconds; every request they started is counted.
Latency percentiles are over successful requests. A shed request (HTTP 503 / RESOURCE_EXHAUSTED)
is counted and the client backs off --shed-backoff-ms (100 ms; the server's Retry-After says 1 s)
before its next one, so shedding does not turn into a busy loop that steals the server's cores. Bodies are the golden pair's correspondences tiled to N
(`requests.py`). Run with the project's Python (`~/.cache/detarnet/venv`), which has grpcio.
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from server import ROOT, Server, proc_kib
from wire import JSON, PROTOBUF, body, grpc_client, http_client


def percentile(sorted_ms: list[float], q: float) -> float | None:
    if not sorted_ms:
        return None
    return sorted_ms[min(len(sorted_ms) - 1, int(q * len(sorted_ms)))]


def run_point(
    make_client, concurrency: int, duration: float, backoff_s: float | None, pid: int | None = None
) -> dict:
    """`concurrency` closed-loop clients from `make_client` for `duration` seconds, after one
    uncounted warm-up call. A shed client waits `backoff_s`, or the server's Retry-After where
    that is None; with the server's `pid`, its peak RSS over the run is sampled too."""
    records: list[tuple[float, str]] = []
    lock = threading.Lock()
    clients = [make_client() for _ in range(concurrency)]
    clients[0]()  # warm-up (first request at a new N), not counted
    start = time.perf_counter()
    deadline = start + duration

    def loop(call) -> None:
        while time.perf_counter() < deadline:
            outcome, ms, retry_after = call()
            with lock:
                records.append((ms, outcome))
            if outcome == "shed":
                time.sleep(retry_after if backoff_s is None else backoff_s)

    threads = [threading.Thread(target=loop, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    peak = 0
    while any(t.is_alive() for t in threads):
        if pid is not None:
            peak = max(peak, proc_kib(pid, "VmRSS"))
        time.sleep(0.05 if pid is None else 0.5)
    for t in threads:
        t.join()
    point = {"concurrency": concurrency, **summary(records, time.perf_counter() - start)}
    if pid is not None:
        point["rss_peak_mib"] = round(peak / 1024, 1)
    return point


def summary(records: list[tuple[float, str]], seconds: float) -> dict:
    """Counts and latency percentiles of successful requests, from (milliseconds, outcome)."""
    ok = sorted(ms for ms, outcome in records if outcome == "ok")
    return {
        "seconds": round(seconds, 3),
        "requests": len(records),
        "ok": len(ok),
        "shed": sum(outcome == "shed" for _, outcome in records),
        "errors": sum(outcome == "error" for _, outcome in records),
        "throughput_rps": round(len(ok) / seconds, 2),
        **{f"{name}_ms": percentile(ok, q) for name, q in (("p50", 0.5), ("p90", 0.9), ("p99", 0.99))},
        "max_ms": ok[-1] if ok else None,
        "loadavg_1m": os.getloadavg()[0],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=5.0, help="seconds per point")
    ap.add_argument("--concurrency", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32, 64])
    ap.add_argument("--n", type=int, default=2560, help="correspondences for the concurrency sweep")
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="*",
        default=[512, 1024, 2560, 5000, 10000],
        help="N for the size sweep at concurrency 1",
    )
    ap.add_argument(
        "--shed-backoff-ms", type=float, default=100.0, help="client pause after a shed (server says 1 s)"
    )
    ap.add_argument("--protocols", nargs="+", default=["http-json", "http-protobuf", "grpc"])
    ap.add_argument("--model-dir", type=Path, default=ROOT / "model")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "load.json")
    ap.add_argument("serve_flags", nargs=argparse.REMAINDER, help="after --: flags for `detarnet serve`")
    args = ap.parse_args()
    flags = [f for f in args.serve_flags if f != "--"]

    results = []
    meta = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "serve_flags": flags,
        "cores": os.cpu_count(),
        "loadavg_start": os.getloadavg(),
        "training_done": Path("/tmp/training-done").exists(),
        "duration_s": args.duration,
        "shed_backoff_ms": args.shed_backoff_ms,
    }
    with Server(flags, args.model_dir) as server:
        meta["rss_after_ready_mib"] = round(proc_kib(server.pid, "VmRSS") / 1024, 1)
        points = [("concurrency", args.n, c) for c in args.concurrency]
        points += [("size", n, 1) for n in args.sizes]
        for (sweep, n, c), protocol in itertools.product(points, args.protocols):
            ctype = JSON if protocol == "http-json" else PROTOBUF
            payload = body(n, ctype)
            if protocol == "grpc":
                make = lambda payload=payload: grpc_client(server.grpc, payload)
            else:
                make = lambda payload=payload, ctype=ctype: http_client(server.http, payload, ctype)
            point = {
                "sweep": sweep,
                "protocol": protocol,
                "n": n,
                **run_point(make, c, args.duration, args.shed_backoff_ms / 1e3),
            }
            point["rss_mib"] = round(proc_kib(server.pid, "VmRSS") / 1024, 1)
            point["peak_rss_mib"] = round(proc_kib(server.pid, "VmHWM") / 1024, 1)
            results.append(point)
            print(
                f"{sweep:11s} {protocol:13s} N={n:<5d} c={c:<3d} ok={point['ok']:<5d} shed={point['shed']:<5d} "
                f"err={point['errors']:<3d} {point['throughput_rps']:7.1f} req/s  p50={point['p50_ms'] or 0:7.1f} "
                f"p90={point['p90_ms'] or 0:7.1f} p99={point['p99_ms'] or 0:7.1f} max={point['max_ms'] or 0:7.1f} ms  "
                f"peak RSS {point['peak_rss_mib']} MiB  load {point['loadavg_1m']:.1f}",
                flush=True,
            )
    meta["loadavg_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "points": results}, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
