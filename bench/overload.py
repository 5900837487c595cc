"""Overload and soak on the release server: HTTP JSON at N = 2560, then gRPC `Register` at the
same N and the clouds route over HTTP and gRPC (`RegisterClouds`; the golden pair's 512
source and target points as the two clouds).

    python bench/overload.py                       # ~24 min, writes bench/results/overload.json
    python bench/overload.py --soak-s 20 --overload-s 10 --baseline-s 5   # smoke
    python bench/overload.py -- --max-in-flight 2  # flags after -- go to `detarnet serve`

Four phases against one instance, the first three for each kind of request in turn (HTTP
JSON's at the top level of the output, the others' under `kinds`):
1. baseline: one closed-loop client, the unloaded latency (p50, p99);
2. capacity: eight closed-loop clients; the capacity is the most answers per second of this
   phase and the baseline (one client may already keep every core busy);
3. overload: `--clients` (256) closed-loop clients, each honouring `Retry-After` (1 s; gRPC's
   RESOURCE_EXHAUSTED is waited out for 1 s alike) when shed: shed answers must be 503 with
   `Retry-After` (RESOURCE_EXHAUSTED), admitted ones keep their latency, nothing fails;
4. soak (HTTP JSON): an open-loop arrival rate of `--soak-fraction` (0.8) of capacity for
   `--soak-s` (900 s), RSS sampled every 10 s: zero errors, RSS flat.
Every answer other than 200 / 503-with-Retry-After counts as an error, connection failures too.
Beside the client's view, each phase reports the server's own mean time per admitted request by
stage (queue, inference, solve, total; from `/metrics`), since the load generator shares the
machine's cores with the server.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import queue
import sys
import threading
import time
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from load import run_point, summary
from server import ROOT, Server, proc_kib, server_means_ms, stage_totals
from wire import JSON, PROTOBUF, body, clouds_body, grpc_client, http_client


def closed_loop(make_client, clients: int, seconds: float, pid: int) -> dict:
    """Closed-loop clients that honour Retry-After when shed (`load.run_point`)."""
    return run_point(make_client, clients, seconds, None, pid)


def open_loop(
    port: int, payload: bytes, rate: float, seconds: float, pid: int, connections: int = 16
) -> dict:
    """Arrivals every 1/rate s, served by a pool of `connections` keep-alive clients; a request
    that waits for a free client counts its wait in its latency."""
    arrivals: queue.Queue[float | None] = queue.Queue()
    records: list[tuple[float, str]] = []
    lock = threading.Lock()

    def worker() -> None:
        call = http_client(port, payload)
        while (arrived := arrivals.get()) is not None:
            outcome, _, _ = call()
            with lock:
                records.append((1e3 * (time.perf_counter() - arrived), outcome))

    threads = [threading.Thread(target=worker) for _ in range(connections)]
    for t in threads:
        t.start()
    rss = []
    start = time.perf_counter()
    next_sample = start
    k = 0
    while (now := time.perf_counter()) < start + seconds:
        due = start + k / rate
        if now >= due:
            arrivals.put(due)
            k += 1
        if now >= next_sample:
            rss.append([round(now - start), round(proc_kib(pid, "VmRSS") / 1024, 1)])
            next_sample += 10
        time.sleep(max(0.0, min(due, next_sample) - time.perf_counter()))
    for _ in threads:
        arrivals.put(None)
    for t in threads:
        t.join()
    return {"rate_per_s": round(rate, 2), **summary(records, time.perf_counter() - start), "rss_mib": rss}


def capacity(result: dict) -> float:
    return max(result["baseline"]["throughput_rps"], result["capacity"]["throughput_rps"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=2560)
    ap.add_argument("--baseline-s", type=float, default=30)
    ap.add_argument("--capacity-s", type=float, default=20)
    ap.add_argument("--overload-s", type=float, default=60)
    ap.add_argument("--clients", type=int, default=256)
    ap.add_argument("--soak-s", type=float, default=900)
    ap.add_argument("--soak-fraction", type=float, default=0.8)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "overload.json")
    ap.add_argument("serve_flags", nargs=argparse.REMAINDER, help="after --: flags for `detarnet serve`")
    args = ap.parse_args()
    flags = [f for f in args.serve_flags if f != "--"]
    payload = body(args.n, JSON)
    pair_pb, clouds_json, clouds_pb = body(args.n, PROTOBUF), clouds_body(JSON), clouds_body(PROTOBUF)
    result = {
        "meta": {
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "serve_flags": flags,
            "cores": os.cpu_count(),
            "cpu": next(
                (
                    line.split(":", 1)[1].strip()
                    for line in Path("/proc/cpuinfo").read_text().splitlines()
                    if line.startswith("model name")
                ),
                "",
            ),
            "n": args.n,
        }
    }
    with Server(flags) as server:
        result["meta"]["rss_after_ready_mib"] = round(proc_kib(server.pid, "VmRSS") / 1024, 1)
        kinds = {
            "http_json": lambda: http_client(server.http, payload),
            "grpc": lambda: grpc_client(server.grpc, pair_pb),
            "clouds_http": lambda: http_client(server.http, clouds_json, path="/register/clouds"),
            "clouds_grpc": lambda: grpc_client(server.grpc, clouds_pb, "RegisterClouds"),
        }
        result["kinds"] = {}

        def phase(into: dict, kind: str, name: str, run) -> None:
            before = stage_totals(server.http)
            into[name] = run()
            into[name]["server_mean_ms"] = server_means_ms(before, stage_totals(server.http))
            shown = {k: v for k, v in into[name].items() if k != "rss_mib"}
            print(kind, name, json.dumps(shown), flush=True)

        for kind, make_client in kinds.items():
            into = result if kind == "http_json" else result["kinds"].setdefault(kind, {})
            for name, clients, seconds in [
                ("baseline", 1, args.baseline_s),
                ("capacity", 8, args.capacity_s),
                ("overload", args.clients, args.overload_s),
            ]:
                phase(into, kind, name, partial(closed_loop, make_client, clients, seconds, server.pid))
            if kind == "http_json":
                rate = args.soak_fraction * capacity(result)
                phase(
                    into,
                    kind,
                    "soak",
                    partial(open_loop, server.http, payload, rate, args.soak_s, server.pid),
                )
        result["meta"]["rss_end_mib"] = round(proc_kib(server.pid, "VmRSS") / 1024, 1)
        result["meta"]["rss_peak_mib"] = round(proc_kib(server.pid, "VmHWM") / 1024, 1)
    for into in [result, *result["kinds"].values()]:
        base, over = into["baseline"], into["overload"]
        into["overload_p99_over_baseline_p99"] = (
            round(over["p99_ms"] / base["p99_ms"], 2) if over["p99_ms"] and base["p99_ms"] else None
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}; overload p99 / baseline p99 = {result['overload_p99_over_baseline_p99']}")


if __name__ == "__main__":
    main()
