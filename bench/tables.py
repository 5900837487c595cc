"""Markdown tables of bench/results/*.json, as pasted into BENCHMARKS.md.

python3 bench/tables.py [RESULTS_DIR]
"""

from __future__ import annotations

import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

RESULTS = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "results"


def read(name: str) -> dict | None:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"
    return str(v)


def table(header: list[str], rows: list[list]) -> None:
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---:" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(fmt(v) for v in row) + " |")
    print()


def models_paired(folder: Path) -> None:
    """bench/models_paired.sh: per model, N and c, the median p50 and throughput over its rounds
    and both protocols, and the speed-up of each model's p50 over the default model's."""
    runs = sorted(folder.glob("*.json"))
    if not runs:
        return
    cells = defaultdict(list)  # (model, n, c) -> [(p50, rps)]
    for path in runs:
        model = path.stem.rsplit("-", 1)[0]
        for point in json.loads(path.read_text())["points"]:
            cells[model, point["n"], point["concurrency"]].append((point["p50_ms"], point["throughput_rps"]))
    print(f"{folder.name}: {len(runs)} runs\n")
    models = sorted({m for m, _, _ in cells})
    base = "detarnet-indoor" if "detarnet-indoor" in models else models[0]
    rows = []
    for (model, n, c), values in sorted(cells.items(), key=lambda kv: (kv[0][1], kv[0][2], kv[0][0])):
        p50 = statistics.median(v[0] for v in values)
        base_p50 = statistics.median(v[0] for v in cells[base, n, c])
        rows.append([model, n, c, len(values), p50, statistics.median(v[1] for v in values), base_p50 / p50])
    table(["model", "N", "c", "runs", "p50 ms", "req/s", f"speed-up vs {base}"], rows)


def main() -> None:
    for suffix in ("", "-small"):  # the default model, then detarnet-indoor-small
        load = read(f"load{suffix}.json")
        if load:
            print(f"load{suffix}.json: {load['meta']}\n")
            cols = [
                "sweep",
                "protocol",
                "N",
                "c",
                "ok",
                "shed",
                "errors",
                "req/s",
                "p50",
                "p90",
                "p99",
                "max",
            ]
            rows = [
                [p["sweep"], p["protocol"], p["n"], p["concurrency"], p["ok"], p["shed"], p["errors"]]
                + [p["throughput_rps"], p["p50_ms"], p["p90_ms"], p["p99_ms"], p["max_ms"]]
                for p in load["points"]
            ]
            table(
                cols + ["peak RSS MiB"],
                [r + [p["peak_rss_mib"]] for r, p in zip(rows, load["points"], strict=True)],
            )
        limit = read(f"limit{suffix}.json")
        if limit:
            print(f"limit{suffix}.json: {limit['meta']}\n")
            peak_cols = list(limit["sizes"][0]["peak_gflops"])
            rows = [
                [
                    r["n"],
                    r["gflop"],
                    *(r["peak_gflops"][k] for k in peak_cols),
                    r["floor_ms_fp32"],
                    r["floor_ms_int8"],
                ]
                + [r["service_http_json_p50_ms"], r.get("service_over_fp32_floor")]
                for r in limit["sizes"]
            ]
            cols = ["N", "GFLOP", *(k.replace("_", " ") + " G/s" for k in peak_cols)]
            table(cols + ["floor fp32 ms", "floor int8 ms", "service p50 ms", "x fp32 floor"], rows)
        peers = read(f"peers{suffix}.json")
        if peers:
            print(f"peers{suffix}.json: {peers['meta']}\n")
            rows = []
            for name, m in peers["methods"].items():
                s, a = m.get("ransac_subset", {}), m.get("all", {})
                rows.append(
                    [
                        name,
                        m["pairs"],
                        m["ms_per_pair_median"],
                        s.get("recall"),
                        s.get("mre_deg"),
                        s.get("mte_m"),
                    ]
                    + [a.get("recall"), a.get("mre_deg"), a.get("mte_m")]
                )
            sub = f"on {peers['meta']['ransac_pairs']} RANSAC pairs"
            cols = [
                "method",
                "pairs",
                "ms/pair",
                f"recall {sub}",
                "MRE",
                "MTE",
                "recall all",
                "MRE all",
                "MTE all",
            ]
            table(cols, rows)
    quant = read("quant.json")
    if quant:
        print(f"quant.json: {quant['meta']}\n")
        rows = [
            [k, quant["speed"][k]["median_ms"], quant["speed"][k]["runs"], quant["speedup_vs_fp32"][k]]
            + [a["recall"], a["mre_deg"], a["mte_m"], a["pairs"]]
            for k, a in quant["accuracy"].items()
        ]
        table(["model", "ms (N=2560)", "runs", "speed-up", "recall", "MRE deg", "MTE m", "pairs"], rows)
        print(f"vs fp32: {quant['vs_fp32']}\n")
    models_paired(RESULTS / "models-paired")


if __name__ == "__main__":
    main()
