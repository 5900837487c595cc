"""Fuzzes the HTTP API from the schema the server serves: schemathesis, every check
(`--checks all`), against the release server on free ports.

    python scripts/fuzz_api.py                     # what the test command runs
    python scripts/fuzz_api.py --max-examples 500  # longer

Two runs over `/openapi.json` as served. The first covers every operation and media type but
one, with every check at its default: a schema-valid request must be answered 2xx (or 404 for
a model name the server does not hold), a schema-invalid one 4xx, and every answer, status and
header must be what the schema documents. The second covers the one left out, the multipart
form of `/register/clouds`: a schema can say that a part holds bytes, not which bytes make a
PLY, PCD or NPY file, so a schema-valid form may carry a file that does not parse, and 400
naming the part is the documented answer to it there; every other check is as strict.
Deterministic: the seed is fixed, so a failure reproduces with the same schemathesis.
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import tempfile
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from server import Server

FORM = ("/register/clouds", "post", "multipart/form-data")
# What the form's run accepts for a schema-valid request: the default's answers to valid data
# that schemathesis expects (2xx; 404 for an unknown model), and 400 for a file that is no scan.
FORM_CONFIG = '[checks.positive_data_acceptance]\nexpected-statuses = ["2xx", 400, 404]\n'
SEED = 1


def split(schema: dict) -> tuple[dict, dict]:
    """(the schema without the form, the schema of the form alone)."""
    path, method, media = FORM
    strict = copy.deepcopy(schema)
    del strict["paths"][path][method]["requestBody"]["content"][media]
    form = copy.deepcopy(schema)
    operation = form["paths"][path]
    content = operation[method]["requestBody"]["content"]
    operation[method]["requestBody"]["content"] = {media: content[media]}
    form["paths"] = {path: {method: operation[method]}}
    return strict, form


def schemathesis(schema: Path, url: str, max_examples: int, config: Path | None) -> int:
    """One run; in the schema's folder, where schemathesis keeps its cache."""
    binary = Path(sys.executable).parent / "schemathesis"
    cmd = [str(binary), *(["--config-file", str(config)] if config else []), "run", str(schema)]
    cmd += ["--url", url, "--checks", "all", "--max-examples", str(max_examples), "--seed", str(SEED)]
    cmd += ["--no-color"]
    return subprocess.run(cmd, check=False, cwd=schema.parent).returncode


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--max-examples", type=int, default=100, help="per operation and phase")
    args = ap.parse_args()
    with Server() as server, tempfile.TemporaryDirectory() as tmp:
        url = f"http://127.0.0.1:{server.http}"
        with urllib.request.urlopen(f"{url}/openapi.json", timeout=10) as r:
            served = json.load(r)
        strict, form = split(served)
        paths = {name: Path(tmp) / f"{name}.json" for name in ("strict", "form")}
        for name, schema in (("strict", strict), ("form", form)):
            paths[name].write_text(json.dumps(schema))
        config = Path(tmp) / "form.toml"
        config.write_text(FORM_CONFIG)
        failed = schemathesis(paths["strict"], url, args.max_examples, None)
        failed |= schemathesis(paths["form"], url, args.max_examples, config)
    print("api fuzz: " + ("FAILED" if failed else "ok"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
