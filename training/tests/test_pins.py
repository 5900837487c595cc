"""The onnxruntime version is set once, in ONNXRUNTIME_VERSION (the Rust build, the set-up and the
container test read it); the formats that cannot read a file repeat it, and must agree."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_every_pin_of_onnxruntime_is_the_one_in_onnxruntime_version():
    version = (ROOT / "ONNXRUNTIME_VERSION").read_text().strip()
    assert re.fullmatch(r"\d+\.\d+\.\d+", version)
    requirements = (ROOT / "training" / "requirements.txt").read_text()
    assert re.findall(r"^onnxruntime==(\S+)$", requirements, re.MULTILINE) == [version]
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert re.findall(r"^ARG ORT_VERSION=(\S+)$", dockerfile, re.MULTILINE) == [version]
