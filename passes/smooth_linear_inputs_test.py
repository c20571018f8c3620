from collections import Counter

import numpy as np
import pytest

from qvla_compiler.passes.smooth_linear_inputs import SmoothLinearInputsPass, input_groups, smoothing_factors
from qvla_compiler.testing import attention_graph, linear_graph, rel_err, run_ort


def _x(c=16, seed=0):
    x = np.random.default_rng(seed).standard_normal((3, 5, c)).astype(np.float32)
    x[..., 3] *= 20  # an outlier channel
    return x


def test_factors_follow_smoothquant_formula():
    lam = smoothing_factors(np.array([4.0, 1.0, 0.0]), np.array([1.0, 4.0, 2.0]), 0.5)
    np.testing.assert_allclose(lam, [2.0, 0.5, 1.0])


def test_norm_and_attention_producers_absorb_smoothing_exactly():
    model, layers = attention_graph(norm=True)
    x = _x()
    y0 = run_ort(model, {"x": x})[0]
    groups, skipped = input_groups(list(layers.values()), list(layers.values()))
    assert not skipped
    assert sorted(g.producer.kind for g in groups) == ["linear", "norm"]  # q/k/v via gamma, o via v
    absmax = {g.x.name: np.random.default_rng(1).uniform(0.5, 30, 16) for g in groups}
    ops = Counter(n.op_type for n in model.graph)
    assert SmoothLinearInputsPass(groups, absmax, 0.5)(model).modified
    assert Counter(n.op_type for n in model.graph) == ops
    assert rel_err(run_ort(model, {"x": x})[0], y0) < 1e-5


def test_graph_input_is_not_smoothed_and_says_why():
    model, layers = linear_graph()
    groups, skipped = input_groups(layers, layers)
    assert groups == [] and "graph input" in skipped["mm0"]


def test_shared_step_weights_are_skipped():
    model, layers = linear_graph(steps=2)
    groups, skipped = input_groups(layers, layers)
    assert groups == [] and all("shared" in r for r in skipped.values())
