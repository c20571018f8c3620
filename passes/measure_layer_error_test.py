import numpy as np
import pytest

from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from ir_testing import linear_graph, run_ort


def _sqnr(ref, got):
    ref, got = ref.astype(np.float64), got.astype(np.float64)
    return 10 * np.log10((ref**2).sum() / ((ref - got) ** 2).sum())


@pytest.mark.parametrize("bits", ["w4a8", "w8a8"])
def test_one_linear_sqnr_is_its_output_error_on_the_buffer(bits):
    """A single quantized linear reads the graph input: both SQNRs are the same number, the one
    computed here from the float and the compiled model's outputs on the buffer."""
    model, _ = linear_graph(k=64, n=32)
    x = np.random.default_rng(0).standard_normal((16, 5, 64)).astype(np.float32)
    reference = run_ort(model, {"x": x})[0]
    config = QuantConfig(bits=bits, layout="all", target="qdq", layer_error=True, smooth=0)
    result = compile_model(model, CalibrationBuffer({"x": x}), config, [("*", "mlp")], noise_input="x")
    (entry,) = [l for l in result.report["layers"] if l["quantized"]]
    expected = _sqnr(reference, run_ort(result.model, {"x": x})[0])
    assert entry["sqnr_db"] == pytest.approx(expected, abs=1e-3)
    assert entry["local_sqnr_db"] == pytest.approx(expected, abs=1e-3)
    assert 10 < expected < (60 if bits == "w8a8" else 35)
