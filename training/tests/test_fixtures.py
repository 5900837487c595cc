import json

import numpy as np
import onnxruntime as ort

from training.fixtures import NAN_BELOW_M, NAN_NETWORK, write_nan_network


def test_the_committed_nan_network_is_what_the_generator_writes(tmp_path):
    for written in write_nan_network(tmp_path):
        assert written.read_bytes() == (NAN_NETWORK / written.name).read_bytes(), written.name


def test_the_nan_network_is_finite_above_its_bound_and_nan_below(tmp_path):
    graph, *_ = write_nan_network(tmp_path)
    x = np.zeros((2, 5, 6), np.float32)
    x[1, 3, 0] = NAN_BELOW_M - 1.0
    translation, logits = ort.InferenceSession(str(graph)).run(
        ["translation", "logits"], {"correspondences": x}
    )
    assert translation.shape == (2, 3) and np.isfinite(translation).all()
    assert np.isfinite(logits[0]).all()
    assert np.isnan(logits[1, 3]) and np.isfinite(np.delete(logits[1], 3)).all()


def test_the_nan_networks_golden_pair_ranks_every_correspondence_apart():
    # The service checks the fixture's answer on this pair at start-up on every CPU; logits
    # within float32 rounding of each other could rank differently on another CPU's kernels.
    golden = json.loads((NAN_NETWORK / "golden.json").read_text())
    logits = np.sort(np.array(golden["logits"], np.float64))
    assert np.isfinite(logits).all() and np.diff(logits).min() > 1e-4
    assert golden["source"] == "consensus" and len(golden["inliers"]) > 0.2 * golden["n"]
