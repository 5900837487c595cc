"""Writes the benchmark's two Kinect-class depth frames: `criterion/data/frame-a.png`,
`frame-b.png` (16-bit, millimetres, 640x480) ten frames apart in one generated room, and
`frames.json` (intrinsics, T_b<-a). `cargo bench --bench scans` and bench/fpfh.py read them.

    python bench/frames.py
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from training import depthcam, features, synth

OUT = ROOT / "criterion" / "data"


def main() -> None:
    rng = np.random.default_rng(9300)
    scene = synth.make_scene(rng)
    poses = synth.make_trajectory(scene, rng, 12)
    cam = depthcam.Camera()
    sensor = depthcam.Sensor(cam, rng)
    for name, index in (("a", 0), ("b", 10)):
        depth, _ = sensor.render(scene, poses[index])
        millimetres = np.rint(depth * 1000).astype(np.uint16)
        Image.fromarray(millimetres).save(OUT / f"frame-{name}.png")
    t_b_a = features.relative_pose(poses[0], poses[10])
    meta = {
        "intrinsics": [cam.fx, cam.fy, cam.cx, cam.cy],
        "depth_scale": 1000.0,
        "t_b_a": t_b_a.tolist(),
    }
    (OUT / "frames.json").write_text(json.dumps(meta, indent=1) + "\n")


if __name__ == "__main__":
    main()
