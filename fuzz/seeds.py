"""Writes the seed inputs of the fuzz corpus (`fuzz/corpus/*/seed-*`): small valid requests of
every shape the decoders take, in JSON and, through `protoc --encode`, in protobuf, and small
scan files in every format the readers take. Run from the repository root:
`python3 fuzz/seeds.py`. What libFuzzer finds beyond them is added beside them.
"""

import json
import pathlib
import random
import struct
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
    clouds(rng)


def points(rng: random.Random, n: int) -> list[list[float]]:
    return [[round(rng.uniform(-2.0, 2.0), 4) for _ in range(3)] for _ in range(n)]


def npy(rows: list[list[float]], dtype: str = "<f4") -> bytes:
    """A C-order [N, 3] .npy (version 1.0) of little- or big-endian float32 / float64."""
    header = f"{{'descr': '{dtype}', 'fortran_order': False, 'shape': ({len(rows)}, 3), }}"
    header += " " * (-(len(header) + 11) % 64) + "\n"
    fmt = dtype[0] + {"f4": "f", "f8": "d"}[dtype[1:]] * 3
    return (
        b"\x93NUMPY\x01\x00"
        + struct.pack("<H", len(header))
        + header.encode()
        + b"".join(struct.pack(fmt, *r) for r in rows)
    )


def ply(rows: list[list[float]], encoding: str) -> bytes:
    """A PLY with an extra property and a face element, in `encoding`."""
    head = f"ply\nformat {encoding} 1.0\nelement vertex {len(rows)}\nproperty float x\n"
    head += "property float y\nproperty float z\nproperty uchar red\n"
    head += "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
    if encoding == "ascii":
        body = "".join(f"{x} {y} {z} 7\n" for x, y, z in rows) + "3 0 1 2\n"
        return (head + body).encode()
    order = "<" if encoding == "binary_little_endian" else ">"
    body = b"".join(struct.pack(order + "fffB", *r, 7) for r in rows)
    return head.encode() + body + struct.pack(order + "Biii", 3, 0, 1, 2)


def pcd(rows: list[list[float]], data: str) -> bytes:
    """A PCD with fields x y z intensity, DATA `data` (binary_compressed: LZF literal runs)."""
    head = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
    head += f"COUNT 1 1 1 1\nWIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
    head += f"POINTS {len(rows)}\nDATA {data}\n"
    if data == "ascii":
        return (head + "".join(f"{x} {y} {z} 1\n" for x, y, z in rows)).encode()
    if data == "binary":
        return head.encode() + b"".join(struct.pack("<ffff", *r, 1.0) for r in rows)
    columns = b"".join(struct.pack("<f", r[k] if k < 3 else 1.0) for k in range(4) for r in rows)
    lzf = b"".join(bytes([len(c) - 1]) + c for c in (columns[i : i + 32] for i in range(0, len(columns), 32)))
    return head.encode() + struct.pack("<II", len(lzf), len(columns)) + lzf


def clouds(rng: random.Random) -> None:
    """`POST /register/clouds`: JSON bodies, protobuf bodies, and scan files."""
    a, b = points(rng, 12), points(rng, 10)
    bodies = {
        "small": {"source": a, "target": b},
        "options": {
            "source": a,
            "target": b,
            "voxel_size": 0.1,
            "source_viewpoint": [0, 0, 1],
            "matching": "sampled",
            "refine_on_scans": False,
            "return_correspondences": True,
            "model": "detarnet-indoor-small",
            "inlier_threshold": 0.2,
            "estimator": "network",
        },
        "one": {"source": [[0, 0, 0]], "target": [[1e5, -1e5, 0]], "voxel_size": 10},
        "empty": {"source": [], "target": b},
    }
    for name, body in bodies.items():
        (CORPUS / "clouds_json" / f"seed-{name}.json").write_text(json.dumps(body))
        flat = " ".join(f"source: {v}" for r in body["source"] for v in r)
        flat += " " + " ".join(f"target: {v}" for r in body["target"] for v in r)
        if "voxel_size" in body:
            flat += f" voxel_size: {body['voxel_size']}"
        if body.get("matching"):
            flat += f' matching: "{body["matching"]}" refine_on_scans: false'
        (CORPUS / "clouds_protobuf" / f"seed-{name}.pb").write_bytes(encode("RegisterCloudsRequest", flat))
    files = {
        "ascii.ply": ply(a, "ascii"),
        "le.ply": ply(a, "binary_little_endian"),
        "be.ply": ply(a, "binary_big_endian"),
        "ascii.pcd": pcd(a, "ascii"),
        "binary.pcd": pcd(a, "binary"),
        "compressed.pcd": pcd(a, "binary_compressed"),
        "f4.npy": npy(a),
        "f8be.npy": npy(a, ">f8"),
    }
    readers = {"ply": "ply_file", "pcd": "pcd_file", "npy": "npy_file"}
    for name, data in files.items():
        (CORPUS / "cloud_file" / f"seed-{name}").write_bytes(data)
        # The same file for the reader of its format, which takes it by its name.
        (CORPUS / readers[name.rsplit(".", 1)[1]] / f"seed-{name}").write_bytes(data)
    forms = {
        "ply": [("source", "a.ply", files["ascii.ply"]), ("target", "b.ply", files["le.ply"])],
        "options": [
            ("source", "a.pcd", files["compressed.pcd"]),
            ("target", "b.npy", files["f4.npy"]),
            ("voxel_size", None, b"0.1"),
            ("source_viewpoint", None, b"[0, 0, 1]"),
            ("matching", None, b"sampled"),
            ("refine_on_scans", None, b"false"),
            ("estimator", None, b"network"),
        ],
        "sniffed": [("source", "scan", files["binary.pcd"]), ("target", "scan", files["f8be.npy"])],
        # Past the cap on parts.
        "many": [(f"o{i}", None, b"1") for i in range(40)],
    }
    for name, parts in forms.items():
        (CORPUS / "multipart_form" / f"seed-{name}.form").write_bytes(form(parts))


def form(parts: list[tuple[str, str | None, bytes]]) -> bytes:
    """A `multipart/form-data` body of (name, file name or None for a text part, bytes), with
    the boundary of `fuzz/targets.rs::FORM_CONTENT_TYPE`."""
    out = b""
    for name, file_name, data in parts:
        disposition = f'form-data; name="{name}"' + (f'; filename="{file_name}"' if file_name else "")
        out += f"--detarnet-fuzz\r\ncontent-disposition: {disposition}\r\n\r\n".encode() + data + b"\r\n"
    return out + b"--detarnet-fuzz--\r\n"


if __name__ == "__main__":
    main()
