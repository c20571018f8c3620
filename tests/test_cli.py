"""The qvla-compile command line on an exported VLA-shaped model."""

import dataclasses
import json

import numpy as np
import onnx
import tiny_vla

from qvla_compiler.cli import CONFIG_OPTIONS, build_parser, config_from_args, main
from qvla_compiler.core.config import QuantConfig


def test_explain_prints_roles_and_writes_nothing(gr00t_dynamo_onnx, tmp_path, capsys):
    out = tmp_path / "o.onnx"
    assert main([str(gr00t_dynamo_onnx), "--explain", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "action_head.dit.blocks.0.attn.q_proj" in text and " q " in text and "llm" in text
    assert not out.exists()


def test_compile_writes_model_and_report(gr00t_dynamo_onnx, tmp_path, capsys):
    buf = tmp_path / "buf.npz"
    np.savez(buf, **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=1))
    out, report = tmp_path / "m.w4a8.onnx", tmp_path / "r.json"
    plots = tmp_path / "plots"
    assert main([str(gr00t_dynamo_onnx), "--calib", str(buf), "-o", str(out), "--report", str(report), "--plot", str(plots)]) == 0
    onnx.checker.check_model(str(out))
    r = json.loads(report.read_text())
    assert {"layers", "nodes_before", "nodes_after", "census", "atm", "ohb", "transforms"} <= set(r)
    assert {"name", "role", "region", "quantized", "bits", "kernel"} <= set(r["layers"][0])
    assert r["census"]["selected"] == r["census"]["on_integer_kernel"] > 0
    assert sorted(p.name for p in plots.iterdir()) == ["atm_alpha.png", "logit_std.png", "ohb_beta.png"]


def test_role_override_changes_selection(gr00t_dynamo_onnx, tmp_path, capsys):
    assert main([str(gr00t_dynamo_onnx), "--explain", "--role-override", "action_head.dit.blocks.*.attn.q_proj=mlp"]) == 0
    lines = [l for l in capsys.readouterr().out.splitlines() if "dit.blocks.0.attn.q_proj" in l]
    assert lines and all(" mlp " in l for l in lines)


def test_bad_override_is_a_one_line_error(gr00t_dynamo_onnx, capsys):
    assert main([str(gr00t_dynamo_onnx), "--explain", "--role-override", "nonsense"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_cli_defaults_are_the_config_defaults():
    # With no options the CLI compiles what QuantConfig() compiles from Python.
    args = build_parser().parse_args(["model.onnx"])
    assert config_from_args(args) == QuantConfig()
    # Every field but the weight-clip grid and the weight keys --keep-float chose (the command line
    # asks for a count, --keep-float N; Python callers may name weights) is reachable from it.
    fields = {f.name for f in dataclasses.fields(QuantConfig)}
    assert fields - set(CONFIG_OPTIONS) == {"clip_divisors", "kept_float"}


def test_cli_options_reach_the_config():
    args = build_parser().parse_args(["m.onnx", "--bits", "w8a8", "--no-atm", "--rotate", "--rotate-block", "32",
                                      "--smooth", "0.25", "--no-smooth-heldout", "--calib-batch", "2"])
    config = config_from_args(args)
    assert (config.bits, config.atm, config.rotate, config.rotate_block, config.smooth, config.smooth_heldout,
            config.calib_batch) == ("w8a8", False, True, 32, 0.25, False, 2)
