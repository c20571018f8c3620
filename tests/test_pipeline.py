"""The pipeline: passes declare what they read and write, the order is checked at construction,
and the Python API runs the same steps as the CLI (identical bytes for every option tried)."""

import dataclasses

import numpy as np
import onnx_ir as ir
import pytest

import tiny_vla
from qvla_compiler.cli import build_parser, config_from_args, main
from qvla_compiler.compiler import compile_model
from qvla_compiler.core.calib_buffer import CalibrationBuffer, load_calibration_buffer
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.model_io import load_model, save_model
from qvla_compiler.ir.results import CompileInputs, PipelineOrderError, Results, Roles, Selection, check_order
from qvla_compiler.passes.fix_inputs import parse_fixed_inputs
from qvla_compiler.passes.fold_attention_temperature import FoldAttentionTemperature
from qvla_compiler.passes.fold_output_balance import FoldOutputBalance
from qvla_compiler.passes.insert_qdq import InsertQdq
from qvla_compiler.passes.select_linears import SelectLinears
from qvla_compiler.pipeline import Pipeline, analysis_passes, compile_inputs, quantization_passes
from ir_testing import linear_graph

_BUFFER = CalibrationBuffer({"x": np.zeros((2, 3, 64), np.float32)})


def _passes(config: QuantConfig, buffer=_BUFFER) -> list:
    results = Results(compile_inputs(buffer, config))
    return [*analysis_passes(results), *quantization_passes(results)]


def test_a_pass_reading_a_result_no_earlier_pass_writes_is_an_error_at_construction():
    results = Results(CompileInputs(QuantConfig()))
    with pytest.raises(PipelineOrderError, match="InsertQdq reads Selection, QuantizedWeights, OpsetConversion"):
        Pipeline([InsertQdq(results)])
    with pytest.raises(PipelineOrderError, match="SelectLinears reads Roles"):
        check_order([SelectLinears(results)])


def test_a_compile_pass_run_alone_without_its_inputs_fails_before_it_runs():
    model, _ = linear_graph()
    with pytest.raises(ir.passes.PreconditionError, match="SelectLinears reads Roles, which no earlier pass wrote"):
        SelectLinears(Results(CompileInputs(QuantConfig())))(model)


OPTIONS = [dict(), dict(atm=False), dict(ohb=False), dict(atm=False, ohb=False), dict(layer_error=True),
           dict(target="qdq"), dict(bits="w4a16"), dict(weights="rtn"), dict(layout="all"), dict(fuse=False),
           dict(kept_float_weights="int8"), dict(per_step_scales=True), dict(smooth=0.5)]


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()) or "default")
@pytest.mark.parametrize("calibrated", [True, False])
def test_every_configuration_has_a_valid_order(options, calibrated):
    config = QuantConfig(**options)
    if not calibrated and config.act_bits is not None:
        pytest.skip("activation bits need a buffer (SelectLinears says so at run time)")
    names = [type(p).__name__ for p in _passes(config, _BUFFER if calibrated else None)]  # check_order ran
    assert ("FoldAttentionTemperature" in names) == (calibrated and config.atm)
    assert ("FoldOutputBalance" in names) == (calibrated and config.ohb)
    assert ("LowerOrtCpu" in names) == (config.target == "ort-cpu")


def test_ohb_without_atm_measures_its_own_student():
    """--no-atm removes the ATM pass; OHB reads the teacher and, without ATM's student, measures one."""
    passes = _passes(QuantConfig(atm=False))
    ohb = next(p for p in passes if isinstance(p, FoldOutputBalance))
    assert not any(isinstance(p, FoldAttentionTemperature) for p in passes)
    assert "StudentStats" in {k.__name__ for k in ohb.optional} and "StudentStats" not in {k.__name__ for k in ohb.reads}


def test_selection_is_read_live_from_the_roles():
    model, layers = linear_graph(steps=2)
    roles = Roles(list(layers), {})
    selection = Selection(roles, QuantConfig(bits="w4a16"), {})
    new = dataclasses.replace(layers[0], name="replaced")
    roles.replace(layers[0], new)
    assert selection.selected[0] is new  # a split Gemm is the MatMul it became, for every later pass


def cli_and_api_bytes(tmp_path, model_path, buffer_path, argv):
    cli_out, api_out = tmp_path / "cli.onnx", tmp_path / "api.onnx"
    for p in (cli_out, api_out):
        p.unlink(missing_ok=True)
    assert main([str(model_path), "--calib", str(buffer_path), "-o", str(cli_out), *argv]) == 0
    args = build_parser().parse_args([str(model_path), "--calib", str(buffer_path), "-o", str(api_out), *argv])
    model = load_model(str(model_path))
    fixed = parse_fixed_inputs(args.fix_input, model) if args.fix_input else None
    buffer = load_calibration_buffer(str(buffer_path), model)
    result = compile_model(model, buffer, config_from_args(args), noise_input=args.noise_input, fixed_inputs=fixed)
    save_model(result.model, str(api_out))
    return cli_out.read_bytes(), api_out.read_bytes()


CLI_OPTIONS = [[], ["--no-atm"], ["--no-ohb"], ["--bits", "w8a8"], ["--bits", "w4a16"], ["--target", "qdq"],
               ["--layout", "all"], ["--no-fuse"], ["--weights", "rtn"], ["--kept-float-weights", "int8"],
               ["--prefer", "memory"], ["--keep-float", "1"], ["--error-budget", "0.5"], ["--per-step-scales"]]


@pytest.mark.parametrize("argv", CLI_OPTIONS, ids=lambda a: " ".join(a) or "default")
def test_the_cli_and_compile_model_write_identical_bytes(gr00t_dynamo_onnx, tmp_path, argv, capsys):
    buf = tmp_path / "buf.npz"
    np.savez(buf, **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=1))
    cli, api = cli_and_api_bytes(tmp_path, gr00t_dynamo_onnx, buf, argv)
    assert cli == api
