import numpy as np
import onnxruntime as ort

from training.fixtures import NAN_BELOW_M, NAN_NETWORK, write_nan_network


def test_the_committed_nan_network_is_what_the_generator_writes(tmp_path):
    for written in write_nan_network(tmp_path):
        assert written.read_bytes() == (NAN_NETWORK / written.name).read_bytes(), written.name


def test_the_nan_network_is_finite_above_its_bound_and_nan_below(tmp_path):
    graph, _ = write_nan_network(tmp_path)
    x = np.zeros((2, 5, 6), np.float32)
    x[1, 3, 0] = NAN_BELOW_M - 1.0
    translation, logits = ort.InferenceSession(str(graph)).run(
        ["translation", "logits"], {"correspondences": x}
    )
    assert translation.shape == (2, 3) and np.isfinite(translation).all()
    assert np.isfinite(logits[0]).all()
    assert np.isnan(logits[1, 3]) and np.isfinite(np.delete(logits[1], 3)).all()
