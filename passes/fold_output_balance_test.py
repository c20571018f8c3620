from collections import Counter

import numpy as np
import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.passes.fold_output_balance import LOG_BETA_CLAMP, FoldOutputBalancePass, LayerGain, output_balance
from qvla_compiler.ir.attention_sites import find_sites, measure
from qvla_compiler.ir.linear import weight_key
from ir_testing import attention_graph, rel_err, run_ort


def test_beta_clamped_and_neutral():
    assert output_balance(1.0, 0.1) == pytest.approx(np.exp(LOG_BETA_CLAMP))
    assert output_balance(0.1, 1.0) == pytest.approx(np.exp(-LOG_BETA_CLAMP))
    assert output_balance(1.02, 1.0) == 1.0


def test_fold_restores_output_rms_and_adds_no_node():
    model, layers = attention_graph()
    x = np.random.default_rng(0).standard_normal((4, 5, 16)).astype(np.float32)
    buf = CalibrationBuffer({"x": x})
    sites = find_sites(list(layers.values()))
    key = weight_key(layers["o"])
    rms = measure(model, sites, buf, 2).output_rms[key]
    beta = output_balance(1.15 * rms, rms)
    assert beta == pytest.approx(1.15)
    y0 = run_ort(model, {"x": x})[0]
    ops = Counter(n.op_type for n in model.graph)
    assert FoldOutputBalancePass([LayerGain(layers["o"], beta)])(model).modified
    assert Counter(n.op_type for n in model.graph) == ops
    assert rel_err(run_ort(model, {"x": x})[0], beta * y0) < 1e-5


def test_beta_one_is_not_modified():
    model, layers = attention_graph()
    assert not FoldOutputBalancePass([LayerGain(layers["o"], 1.0)])(model).modified
