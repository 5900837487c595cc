"""The PNGs of BENCHMARKS.md from bench/results/{load,peers,limit}[-small].json (each plot skipped if
its input is missing): the default model's, and `detarnet-indoor-small`'s beside it.

~/.cache/detarnet/venv/bin/python bench/plots.py [RESULTS_DIR]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

RESULTS = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent / "results"
PROTOCOLS = ("http-json", "http-protobuf", "grpc")


def read(name: str) -> dict | None:
    path = RESULTS / name
    return json.loads(path.read_text()) if path.exists() else None


def save(fig, name: str) -> None:
    fig.tight_layout()
    fig.savefig(RESULTS / name, dpi=80)
    print(f"wrote {RESULTS / name}")


def accuracy_vs_time(peers: dict, png: str) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    # Each method's recall over all the pairs it ran (RANSAC's budget stops it after a few): the
    # subset shared with RANSAC can be one pair, too few to place anything on this axis.
    for i, (name, m) in enumerate(peers["methods"].items()):
        ms = m["ms_per_pair_median"]
        if "all" in m:
            recall = m["all"]["recall"]
            ax.scatter(ms, recall, s=40)
            ax.annotate(
                f"{name} ({m['pairs']})",
                (ms, recall),
                textcoords="offset points",
                xytext=(4, 6 + 10 * (i % 3)),
                fontsize=8,
            )
        else:
            ax.axvline(ms, ls="--", color="grey")
            ax.annotate(f"{name}\n(time only)", (ms, 0.5), fontsize=8, color="grey", rotation=90)
    ax.set_xscale("log")
    ax.set_ylim(-0.05, 1.05)
    ax.set_xlabel("median time per pair (ms, log)")
    ax.set_ylabel("recall (5 deg, 15 cm) over the method's pairs (count)")
    ax.set_title(
        f"{peers['meta']['set']}, {Path(peers['meta']['onnx']).stem}: accuracy vs time, one pair at a time"
    )
    ax.grid(alpha=0.3, which="both")
    save(fig, png)


def latency_vs_concurrency(load: dict, model: str, name: str) -> None:
    fig, (lat, thr) = plt.subplots(1, 2, figsize=(11, 4))
    shed_ax = thr.twinx()
    for proto in PROTOCOLS:
        pts = [
            p for p in load["points"] if p["sweep"] == "concurrency" and p["protocol"] == proto and p["ok"]
        ]
        if not pts:
            continue
        c = [p["concurrency"] for p in pts]
        (line,) = lat.plot(c, [p["p50_ms"] for p in pts], marker="o", label=f"{proto} p50")
        lat.plot(c, [p["p99_ms"] for p in pts], ls="--", color=line.get_color(), label=f"{proto} p99")
        thr.plot(c, [p["throughput_rps"] for p in pts], marker="o", label=proto)
        shed = [p["shed"] / max(p["requests"], 1) for p in pts]
        shed_ax.plot(c, [100 * s for s in shed], ls=":", color=line.get_color())
    n = load["points"][0]["n"]
    for ax, title in (
        (lat, f"{model}: latency of successful requests, N={n}"),
        (thr, "throughput (solid, req/s); % of requests shed (dotted)"),
    ):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("concurrent clients")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    lat.set_yscale("log")
    lat.set_ylabel("ms")
    thr.set_ylabel("successful req/s")
    shed_ax.set_ylabel("% shed (503 / RESOURCE_EXHAUSTED)")
    shed_ax.set_ylim(0, 100)
    save(fig, name)


def latency_vs_n(models: list[tuple[str, dict, dict | None]]) -> None:
    """models: (name, load results, limit results) each; one colour per protocol, one line style
    per model, the fp32 floor of each model in black."""
    fig, ax = plt.subplots(figsize=(8, 5))
    colours = dict(zip(PROTOCOLS, ("C0", "C1", "C2"), strict=True))
    for (model, load, limit), style in zip(models, ("-", "-."), strict=False):
        for proto in PROTOCOLS:
            pts = [p for p in load["points"] if p["sweep"] == "size" and p["protocol"] == proto and p["ok"]]
            if pts:
                ax.plot(
                    [p["n"] for p in pts],
                    [p["p50_ms"] for p in pts],
                    style,
                    marker="o",
                    color=colours[proto],
                    label=f"{model} {proto} p50, c=1",
                )
        if limit:
            rows = limit["sizes"]
            ax.plot(
                [r["n"] for r in rows],
                [r["floor_ms_fp32"] for r in rows],
                "k" + style,
                lw=0.8,
                label=f"{model} fp32 MatMul floor",
            )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("correspondences N")
    ax.set_ylabel("ms")
    ax.set_title("end-to-end latency vs N (loopback)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    save(fig, "latency-vs-n.png")


def main() -> None:
    sized = []
    for model, suffix in (("detarnet-indoor", ""), ("detarnet-indoor-small", "-small")):
        load, peers, limit = (read(f"{kind}{suffix}.json") for kind in ("load", "peers", "limit"))
        if peers:
            accuracy_vs_time(peers, f"accuracy-vs-time{suffix}.png")
        if load:
            latency_vs_concurrency(load, model, f"latency-vs-concurrency{suffix}.png")
            sized.append((model, load, limit))
    if sized:
        latency_vs_n(sized)


if __name__ == "__main__":
    main()
