"""Writes the seed inputs of the fuzz corpus (`fuzz/corpus/*/seed-*`): small valid requests of
every shape the decoders take, in JSON and, through `protoc --encode`, in protobuf. Run from the
repository root: `python3 fuzz/seeds.py`. What libFuzzer finds beyond them is added beside them.
"""

import json
import pathlib
import random
import subprocess

CORPUS = pathlib.Path("fuzz/corpus")


def rows(rng: random.Random, n: int, spread: float = 2.0) -> list[list[float]]:
    out = []
    for _ in range(n):
        x = [round(rng.uniform(-spread, spread), 4) for _ in range(3)]
        out.append(x + [round(v + 0.3, 4) for v in x])
    return out


def text_format(body: dict) -> str:
    """`body` as protobuf text format of `detarnet.v1.RegisterRequest`."""
    parts = [f"correspondences: {v}" for r in body["correspondences"] for v in r]
    parts += [f'{k}: "{body[k]}"' for k in ("model", "estimator") if body.get(k)]
    if body.get("inlier_threshold") is not None:
        parts.append(f"inlier_threshold: {body['inlier_threshold']}")
    parts += [f"{k}: true" for k in ("refine", "return_logits") if body.get(k)]
    return " ".join(parts)


def encode(message: str, text: str) -> bytes:
    command = ["protoc", "-Iproto", f"--encode=detarnet.v1.{message}", "proto/detarnet.proto"]
    return subprocess.run(command, input=text.encode(), capture_output=True, check=True).stdout


def main() -> None:
    rng = random.Random(7)
    bodies = {
        "small": {"correspondences": rows(rng, 8)},
        "options": {
            "correspondences": rows(rng, 12),
            "model": "detarnet-indoor-small",
            "inlier_threshold": 0.05,
            "refine": True,
            "estimator": "network",
            "return_logits": True,
        },
        "consensus": {"correspondences": rows(rng, 6), "estimator": "consensus", "inlier_threshold": None},
        "extreme": {"correspondences": [[1e5, -1e5, 0, 1e5, 1e5, -1e5]] * 4, "inlier_threshold": 10},
        "empty": {"correspondences": []},
    }
    for name, body in bodies.items():
        (CORPUS / "json_request" / f"seed-{name}.json").write_text(json.dumps(body))
        (CORPUS / "protobuf_request" / f"seed-{name}.pb").write_bytes(
            encode("RegisterRequest", text_format(body))
        )
    batches = {"two": ["small", "options"], "one": ["extreme"], "mixed": ["small", "consensus", "empty"]}
    for name, members in batches.items():
        text = " ".join("pairs { " + text_format(bodies[m]) + " }" for m in members)
        (CORPUS / "protobuf_batch" / f"seed-{name}.pb").write_bytes(encode("RegisterBatchRequest", text))


if __name__ == "__main__":
    main()
