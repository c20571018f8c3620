from collections import Counter

import numpy as np
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.passes.fold_attention_temperature import (
    ALPHA_CLIP, FoldAttentionTemperaturePass, HeadScale, attention_temperature)
from qvla_compiler.ir.attention_sites import find_sites, measure
from qvla_compiler.ir.linear import weight_key
from ir_testing import attention_graph, run_ort


def _buffer(c=16, n=6, seed=3):
    return CalibrationBuffer({"x": np.random.default_rng(seed).standard_normal((n, 7, c)).astype(np.float32)})


def test_alpha_is_clipped_and_neutral_band_is_exactly_one():
    alpha = attention_temperature(np.array([1.0, 1.0, 1.0, 1.0]), np.array([0.5, 2.0, 1.03, 0.97]))
    assert alpha[0] == pytest.approx(ALPHA_CLIP[1]) and alpha[1] == pytest.approx(ALPHA_CLIP[0])
    assert alpha[2] == 1.0 and alpha[3] == 1.0


def test_known_temperature_drift_is_recovered_within_two_percent():
    teacher, _ = attention_graph(k_scale=1.0)
    student, layers = attention_graph(k_scale=1.2)  # logits 1.2x too sharp: alpha should be 1/1.2
    buf = _buffer()
    sites_t = find_sites(list(attention_graph()[1].values()))
    sites_s = find_sites(list(layers.values()))
    key = weight_key(layers["q"])
    std_t = measure(teacher, sites_t, buf, 4).logit_std[key]
    std_s = measure(student, sites_s, buf, 4).logit_std[key]
    alpha = attention_temperature(std_t, std_s)
    assert np.allclose(alpha, 1 / 1.2, rtol=0.02)
    ops_before = Counter(n.op_type for n in student.graph)
    assert FoldAttentionTemperaturePass([HeadScale(layers["q"], alpha)])(student).modified
    assert Counter(n.op_type for n in student.graph) == ops_before  # constants only
    std_after = measure(student, sites_s, buf, 4).logit_std[key]
    assert np.allclose(std_after, std_t, rtol=0.02)


def test_fold_scales_exactly_the_heads_logits():
    model, layers = attention_graph(heads=2)
    x = _buffer().arrays["x"]
    alpha = np.array([1.2, 0.9], np.float32)
    ref, _ = attention_graph(heads=2)
    # reference: scale the logits of each head explicitly by editing W_q/b_q columns in numpy
    wq = ref.graph.initializers["Wq"].const_value.numpy() * np.repeat(alpha, 8)[None, :]
    bq = ref.graph.initializers["bq"].const_value.numpy() * np.repeat(alpha, 8)
    import onnx_ir as ir
    ref.graph.initializers["Wq"].const_value = ir.tensor(wq)
    ref.graph.initializers["bq"].const_value = ir.tensor(bq)
    FoldAttentionTemperaturePass([HeadScale(layers["q"], alpha)])(model)
    np.testing.assert_allclose(run_ort(model, {"x": x})[0], run_ort(ref, {"x": x})[0], rtol=1e-5, atol=1e-6)


def test_all_ones_is_not_modified():
    model, layers = attention_graph()
    assert not FoldAttentionTemperaturePass([HeadScale(layers["q"], np.ones(2, np.float32))])(model).modified
