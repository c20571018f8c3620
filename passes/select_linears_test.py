import pytest

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.errors import QvlaInputError
from qvla_compiler.ir.results import Selection
from qvla_compiler.passes.select_linears import SelectLinears, no_noise_hint
from ir_testing import compile_results, linear_graph, op_types


def test_selection_opens_one_record_per_selected_linear_and_changes_nothing():
    model, layers = linear_graph(steps=2)  # action-region MLP linears: the default layout quantizes them
    results = compile_results(QuantConfig(bits="w4a16"), layers=layers, select=False)
    assert not SelectLinears(results)(model).modified
    assert results[Selection].transforms == {"mm0": {"smoothed": False, "rotated": False}, "mm1": {"smoothed": False, "rotated": False}}
    assert op_types(model) == ["Add", "Add", "MatMul", "MatMul"]


def test_empty_selection_is_bad_input_naming_the_layout():
    model, layers = linear_graph()  # one llm linear
    results = compile_results(QuantConfig(layout="dit-mlp", bits="w4a16"), layers=layers, select=False)
    with pytest.raises(QvlaInputError, match="layout 'dit-mlp' selects none of the 1 linears.*--noise-input"):
        SelectLinears(results)(model)


def test_a_vision_tower_alone_is_told_so_not_to_name_a_noise_input():
    model, layers = linear_graph()
    layers[0].region = "vision"  # every linear reads the images alone
    results = compile_results(QuantConfig(bits="w4a16"), layers=layers, select=False)
    with pytest.raises(QvlaInputError, match="only linears are in regions no layout quantizes \\(1 vision;.*read the images alone") as exc:
        SelectLinears(results)(model)
    assert "--noise-input" not in str(exc.value)
    layers[0].region = "io"  # nothing depends on a recognised input: a noise input may be unnamed
    assert "--noise-input NAME" in no_noise_hint(model, layers)


def test_activation_bits_need_a_buffer():
    model, layers = linear_graph()
    with pytest.raises(QvlaInputError, match="calibration buffer"):
        SelectLinears(compile_results(QuantConfig(bits="w8a8"), layers=layers, select=False))(model)
    import numpy as np
    buffer = CalibrationBuffer({"x": np.zeros((2, 3, 64), np.float32)})
    SelectLinears(compile_results(QuantConfig(bits="w8a8"), buffer, layers, select=False))(model)
