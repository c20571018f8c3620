"""qvla-compile on torch-exported VLA-shaped models (GR00T- and pi0-style, dynamo and legacy)."""

from collections import Counter

import numpy as np
import onnx
import onnx_ir as ir
import pytest
import tiny_vla

from qvla_compiler.core.calib_buffer import CalibrationBuffer
from qvla_compiler.compiler import analyze, compile_model
from qvla_compiler.core.config import QuantConfig
from qvla_compiler.core.model_io import load_model
from ir_testing import reparameterize, run_ort

INTEGER_ROLES = {("llm", r) for r in ("q", "k", "v", "o", "mlp")} | {("action", "mlp")}


def _buffer(path, n=16):
    return CalibrationBuffer(tiny_vla.make_inputs(path, batch=n, seed=1))


def _rel(y, ref):
    return float(np.abs(y - ref).mean() / np.abs(ref).mean())


@pytest.mark.parametrize("bits", ["w8a8", "w4a8"])
def test_default_layout_quantizes_llm_and_dit_mlp_on_integer_kernels(vla_onnx, bits):
    buf = _buffer(vla_onnx)
    result = compile_model(load_model(vla_onnx), buf, QuantConfig(bits=bits))
    proto = ir.serde.serialize_model(result.model)
    onnx.checker.check_model(proto)
    layers = result.report["layers"]
    for layer in layers:
        expected = (layer["region"], layer["role"]) in INTEGER_ROLES
        assert layer["quantized"] == expected, layer
        assert layer["on_integer_kernel"] == expected, layer
    assert not [l for l in layers if l["region"] == "action" and l["role"] in "qkvo" and l["quantized"]]
    census = result.report["census"]
    assert census["selected"] == census["on_integer_kernel"] > 0
    ref = run_ort(load_model(vla_onnx), buf.arrays)[0]
    y = run_ort(result.model, buf.arrays, optimize=True)[0]
    assert _rel(y, ref) < (0.02 if bits == "w8a8" else 0.15)


    # head rotation follows the weight bits by default, and the report says so for 4-bit weights
    transforms = result.report["transforms"]
    o_layers = [l["name"] for l in layers if l["role"] == "o" and l["quantized"]]
    assert result.report["config"]["rotate_heads"] == (bits == "w8a8")
    if bits == "w4a8":
        assert o_layers and not any(transforms[n]["rotated"] for n in o_layers)
        assert all("off by default for 4-bit" in transforms[n]["rotate_skipped"] for n in o_layers)


def test_reparameterization_is_exact_in_float(vla_onnx):
    buf = _buffer(vla_onnx)
    model = load_model(vla_onnx)
    ref = run_ort(model, buf.arrays)[0]
    layers = analyze(model)
    # Plain SmoothQuant: the held-out choice may keep alpha = 0 for a layer, and this test is
    # about the exactness of the folds, so every layer must be smoothed (and every O input rotated).
    config = QuantConfig(layout="all", rotate=True, rotate_residual=True, smooth_heldout=False, rotate_heldout=False)
    selected = [l for l in layers if config.selects(l.region, l.role)]
    transforms = reparameterize(model, layers, selected, buf, config)
    assert any(t["smoothed"] for t in transforms.values())
    assert any(t.get("rotate_into") == "residual stream" for t in transforms.values()), transforms
    if "gr00t" in vla_onnx.name:  # pi0's prefix V is also read by the expert: no rotation folds there
        assert any(t["rotated"] for t in transforms.values())
    y = run_ort(model, buf.arrays)[0]
    assert float(np.abs(y - ref).max() / np.abs(ref).max()) < 1e-5


def test_heldout_reparameterization_is_exact_and_says_why_per_o_projection(vla_onnx):
    """The held-out choices (some layers unsmoothed, some rotations dropped) still fold exactly,
    and every O projection is either rotated or carries the reason it is not."""
    buf = _buffer(vla_onnx)
    model = load_model(vla_onnx)
    ref = run_ort(model, buf.arrays)[0]
    layers = analyze(model)
    config = QuantConfig(layout="all", rotate=True, rotate_heldout=True)
    selected = [l for l in layers if config.selects(l.region, l.role)]
    transforms = reparameterize(model, layers, selected, buf, config)
    o_layers = [l.name for l in selected if l.role == "o"]
    assert o_layers and all(transforms[n]["rotated"] or transforms[n].get("rotate_skipped") for n in o_layers)
    checked = [n for n in o_layers if "rotate_heldout_error" in transforms[n]]
    if "gr00t" in vla_onnx.name:
        assert checked
    y = run_ort(model, buf.arrays)[0]
    assert float(np.abs(y - ref).max() / np.abs(ref).max()) < 1e-5


def test_quantvla_passes_add_no_node(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx)
    on = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(rotate=True))
    off = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(smooth=0, rotate=False, atm=False, ohb=False))
    assert Counter(n.op_type for n in on.model.graph) == Counter(n.op_type for n in off.model.graph)
    for name, alphas in on.report["atm"].items():
        assert all(a == 1.0 or 0.8 <= a <= 1.25 for a in alphas), name
    assert all(b == 1.0 or abs(np.log(b)) <= 0.3 + 1e-6 for b in on.report["ohb"].values())


@pytest.mark.parametrize("bits,block", [("w4a8", 0), ("w4a8", 32), ("w8a16", 0)])
def test_qdq_target_is_valid_onnx(pi0_dynamo_onnx, bits, block):
    buf = _buffer(pi0_dynamo_onnx, n=4)
    result = compile_model(load_model(pi0_dynamo_onnx), buf, QuantConfig(bits=bits, weight_block=block, target="qdq"))
    ops = Counter(n.op_type for n in result.model.graph)
    assert ops["DequantizeLinear"] > 0 and "MatMulIntegerToFloat" not in ops
    onnx.checker.check_model(ir.serde.serialize_model(result.model))
    assert np.isfinite(run_ort(result.model, buf.arrays)[0]).all()


@pytest.mark.parametrize("layout", ["llm", "dit-mlp", "all"])
def test_ablation_layouts_select_what_they_say(gr00t_legacy_onnx, layout):
    buf = _buffer(gr00t_legacy_onnx, n=4)
    result = compile_model(load_model(gr00t_legacy_onnx), buf, QuantConfig(bits="w8a8", layout=layout))
    regions = {(l["region"], l["role"]) for l in result.report["layers"] if l["quantized"]}
    wanted = {"llm": {("llm", r) for r in ("q", "k", "v", "o", "mlp")}, "dit-mlp": {("action", "mlp")},
              "all": INTEGER_ROLES | {("action", r) for r in "qkvo"}}[layout]
    assert regions == wanted
    assert result.report["census"]["selected"] == result.report["census"]["on_integer_kernel"]


def test_per_step_scales_give_each_step_its_own_activation_scale(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx, n=8)
    shared = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w8a8"))
    per_step = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w8a8", per_step_scales=True))

    def scales(report):
        out = {}
        for l in report["layers"]:
            if l["quantized"] and l["region"] == "action":
                out.setdefault(l["name"], set()).add(l["act_scale"])
        return out

    assert all(len(s) == 1 for s in scales(shared.report).values())
    assert any(len(s) > 1 for s in scales(per_step.report).values())
    assert per_step.report["census"]["selected"] == per_step.report["census"]["on_integer_kernel"]


@pytest.mark.parametrize("external_in,flags,external_out", [
    (True, [], True), (True, ["--no-external-data"], False), (False, [], False), (False, ["--external-data"], True)])
def test_external_data_in_and_out(gr00t_legacy_onnx, tmp_path, external_in, flags, external_out):
    """The output keeps its weights as the input did unless told otherwise, and never refers to the
    input's data file."""
    from qvla_compiler import cli

    src = tmp_path / "in" / "model.onnx"
    src.parent.mkdir()
    onnx.save_model(onnx.load(gr00t_legacy_onnx), src, save_as_external_data=external_in, location="model.onnx.data",
                    size_threshold=0)
    buf = tmp_path / "buf.npz"
    np.savez(buf, **tiny_vla.make_inputs(src, batch=4, seed=1))
    out = tmp_path / "out" / "model.w8a8.onnx"
    assert cli.main([str(src), "--calib", str(buf), "-o", str(out), "--bits", "w8a8", *flags]) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["model.w8a8.onnx"] + ["model.w8a8.onnx.data"] * external_out
    locations = {e.value for t in onnx.load(str(out), load_external_data=False).graph.initializer
                 for e in t.external_data if e.key == "location"}
    assert locations == ({"model.w8a8.onnx.data"} if external_out else set())
    feeds = tiny_vla.make_inputs(src, batch=2, seed=3)
    import onnxruntime as ort

    y = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    ref = ort.InferenceSession(str(src), providers=["CPUExecutionProvider"]).run(None, feeds)[0]
    assert _rel(y, ref) < 0.02


@pytest.mark.parametrize("bits,block", [("w4a16", 0), ("w4a16", 32), ("w8a16", 32)])
def test_weight_only_schemes_with_a_buffer_compile_on_integer_kernels(gr00t_dynamo_onnx, bits, block):
    """Weight-only INT4 or blocked weights reach ORT as QDQ first (the ATM/OHB student runs on it):
    the model must be at opset 21 by then, for both targets (this failed at opset 18 before)."""
    buf = _buffer(gr00t_dynamo_onnx)
    for target in ("ort-cpu", "qdq"):
        result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits=bits, weight_block=block, target=target))
        onnx.checker.check_model(ir.serde.serialize_model(result.model))
        if target == "ort-cpu":
            assert result.report["census"]["selected"] == result.report["census"]["on_integer_kernel"] > 0
        ref = run_ort(load_model(gr00t_dynamo_onnx), buf.arrays)[0]
        assert _rel(run_ort(result.model, buf.arrays, optimize=True)[0], ref) < 0.15


def test_compiled_bytes_do_not_depend_on_the_compiling_cpu(gr00t_dynamo_onnx, tmp_path, monkeypatch):
    """Two build machines, one with VNNI and one without (the CPU probe mocked): the default W8A8
    compile gives the same bytes; the deployment CPU is the --cpu option, recorded in the report."""
    import hashlib
    import json

    from qvla_compiler import cli
    from qvla_compiler.core import config as config_module

    buf = tmp_path / "buf.npz"
    np.savez(buf, **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=1))
    digests = []
    for saturates in (True, False):
        monkeypatch.setattr(config_module, "u8s8_saturates", lambda s=saturates: s)
        out = tmp_path / f"m{saturates}.onnx"
        report = tmp_path / f"r{saturates}.json"
        assert cli.main([str(gr00t_dynamo_onnx), "--calib", str(buf), "--bits", "w8a8", "-o", str(out), "--report", str(report)]) == 0
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
        r = json.loads(report.read_text())["config"]
        assert (r["cpu"], r["weight_qmax"]) == ("generic", 63)  # any x86 CPU: the U8S8-safe grid
    assert digests[0] == digests[1]
    vnni = tmp_path / "vnni.onnx"
    assert cli.main([str(gr00t_dynamo_onnx), "--calib", str(buf), "--bits", "w8a8", "--cpu", "vnni", "-o", str(vnni)]) == 0
    assert hashlib.sha256(vnni.read_bytes()).hexdigest() != digests[0]  # full-range weights for a VNNI target


def test_layer_error_is_off_by_default_and_upstream_error_only_lowers_the_cumulative_figure(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx, 8)
    plain = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig())
    assert not any("sqnr_db" in l for l in plain.report["layers"])
    result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(layer_error=True))
    quantized = [l for l in result.report["layers"] if l["quantized"]]
    assert quantized and all(l["sqnr_db"] is not None and l["local_sqnr_db"] is not None for l in quantized)
    # the first quantized linear reads only float values: nothing upstream, the two agree
    first = quantized[0]
    assert first["sqnr_db"] == pytest.approx(first["local_sqnr_db"], abs=1e-3)
    # further down, upstream rounding adds to what reaches a linear's output
    assert np.mean([l["sqnr_db"] for l in quantized]) < np.mean([l["local_sqnr_db"] for l in quantized])


def test_explain_error_prints_the_linears_worst_first(gr00t_dynamo_onnx, tmp_path, capsys):
    from qvla_compiler import cli

    buf = tmp_path / "buf.npz"
    np.savez(buf, **tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=8, seed=1))
    assert cli.main([str(gr00t_dynamo_onnx), "--calib", str(buf), "-o", str(tmp_path / "out.onnx"), "--explain-error"]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = next(i for i, l in enumerate(lines) if "own SQNR dB" in l)
    rows = [l.split() for l in lines[header + 1:] if not l.startswith("qvla-compile")]
    own = [float(r[-2]) for r in rows]
    assert len(rows) > 4 and own == sorted(own)


def test_keep_float_keeps_the_weights_with_the_worst_own_error(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx, 8)
    measured = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w4a4", layer_error=True))
    worst = {}
    for l in measured.report["layers"]:
        if l["quantized"]:
            worst[l["weight"]] = min(worst.get(l["weight"], np.inf), l["local_sqnr_db"])
    expected = sorted(worst, key=lambda w: (worst[w], w))[:2]
    result = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits="w4a4", keep_float=2))
    kept = result.report["kept_float"]
    assert [k["weight"] for k in kept] == expected and list(result.report["config"]["kept_float"]) == expected
    layers = result.report["layers"]
    assert all(not l["quantized"] for l in layers if l["weight"] in expected)
    census = result.report["census"]
    assert census["selected"] == census["on_integer_kernel"] == measured.report["census"]["selected"] - sum(
        len(k["linears"]) for k in kept)
    with pytest.raises(Exception, match="keep_float must be >= 0"):
        QuantConfig(keep_float=-1)


def test_atm_and_ohb_neutral_bands_are_the_configured_ones(gr00t_dynamo_onnx):
    from qvla_compiler.core.errors import QvlaInputError

    buf = _buffer(gr00t_dynamo_onnx, 8)
    reports = {band: compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(
        bits="w4a4", layout="all", target="qdq", atm_neutral=band, ohb_neutral=band)).report for band in (0.0, 0.2)}
    moved = lambda r: sum(a != 1.0 for v in r["atm"].values() for a in v) + sum(b != 1.0 for b in r["ohb"].values())  # noqa: E731
    assert moved(reports[0.2]) == 0 < moved(reports[0.0])
    with pytest.raises(QvlaInputError, match="atm_neutral must be in"):
        QuantConfig(atm_neutral=0.25)


@pytest.mark.parametrize("kept, attention", [("int8", "int8"), ("int4", "float")])
def test_float_remainder_weight_only_options(gr00t_dynamo_onnx, kept, attention):
    """--kept-float-weights / --attention-weights: the linears the layout leaves float (K >= 16)
    get integer weights and keep float activations in the graph (MatMulNBits in ORT's, at accuracy
    level 4 as ORT lowers that QDQ form itself: int8 compute per K block); the action head's q/k/v/o only with --attention-weights; the layout's linears are as
    without them, and the output stays near the float model's."""
    buf = _buffer(gr00t_dynamo_onnx, 8)
    plain = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig())
    result = compile_model(load_model(gr00t_dynamo_onnx), buf,
                           QuantConfig(kept_float_weights=kept, attention_weights=attention))
    onnx.checker.check_model(ir.serde.serialize_model(result.model))
    attn = lambda l: l["region"] == "action" and l["role"] in "qkvo"  # noqa: E731
    rest_layers = [l for l in result.report["layers"] if l["weight_only"]]
    expected = [l for l in plain.report["layers"] if not l["quantized"] and l["in_features"] >= 16
                and (attention != "float" or not attn(l))]
    assert [l["name"] for l in rest_layers] == [l["name"] for l in expected] and rest_layers
    assert any(attn(l) for l in rest_layers) == (attention != "float")
    for l in rest_layers:
        assert l["bits"] == ("w8a16" if attn(l) or kept == "int8" else "w4a16") and l["kernel"] == "MatMulNBits"
    census = result.report["census"]
    assert census["weight_only"] == census["weight_only_on_integer_kernel"] == len(rest_layers)
    assert census["selected"] == census["on_integer_kernel"] == plain.report["census"]["selected"]
    nbits = [n for n in result.model.graph if n.op_type == "MatMulNBits"]
    assert len(nbits) == len(rest_layers)  # the layout's W4A8 linears are MatMulIntegerToFloat
    assert all(n.attributes["accuracy_level"].as_int() == 4 for n in nbits)
    feeds = tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=9)
    ref = run_ort(load_model(gr00t_dynamo_onnx), feeds)[0]
    err = {name: _rel(run_ort(r.model, feeds)[0], ref) for name, r in (("plain", plain), ("rest", result))}
    assert err["rest"] < err["plain"] + (0.01 if kept == "int8" else 0.1), err


def test_weight_only_options_leave_kept_float_weights_float(gr00t_dynamo_onnx):
    buf = _buffer(gr00t_dynamo_onnx, 8)
    result = compile_model(load_model(gr00t_dynamo_onnx), buf,
                           QuantConfig(kept_float_weights="int8", attention_weights="int8", keep_float=1))
    kept = result.report["kept_float"][0]["weight"]
    assert all(not l["quantized"] and not l["weight_only"] for l in result.report["layers"] if l["weight"] == kept)


def test_fuse_keeps_every_integer_kernel_and_the_float_numbers(gr00t_dynamo_onnx, tmp_path):
    """--fuse: the float remainder fused into ORT's contrib kernels; the census and the integer
    weights are those of the unfused build; weight-only agrees to 1e-3 (ORT runs it as MatMulNBits
    at accuracy level 4, which rounds its input to int8 per block at run time: a 1e-7 difference of
    the fused float remainder can flip one rounding on a CPU with VNNI), W4A8
    to its rounding; the saved file passes onnx.checker and loads in ORT."""
    from qvla_compiler.core.model_io import save_model

    buf = _buffer(gr00t_dynamo_onnx, 8)
    feeds = tiny_vla.make_inputs(gr00t_dynamo_onnx, batch=4, seed=9)
    for bits, tol in (("w4a16", 1e-3), ("w4a8", 2e-2)):
        plain = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits=bits, fuse=False))
        fused = compile_model(load_model(gr00t_dynamo_onnx), buf, QuantConfig(bits=bits, fuse=True))
        assert fused.report["fusions"] and fused.report["census"] == plain.report["census"]
        assert fused.model.graph.num_nodes() < plain.model.graph.num_nodes()
        integer = lambda m: sorted(v.const_value.numpy().tobytes() for v in m.graph.initializers.values()  # noqa: E731
                                   if v.dtype in (ir.DataType.INT8, ir.DataType.INT4, ir.DataType.UINT8) and v.const_value.size > 16)
        assert integer(fused.model) == integer(plain.model)
        assert _rel(run_ort(fused.model, feeds, optimize=True)[0], run_ort(plain.model, feeds, optimize=True)[0]) < tol
    save_model(fused.model, tmp_path / "fused.onnx")
    import onnx
    import onnxruntime as ort

    onnx.checker.check_model(str(tmp_path / "fused.onnx"))  # no schema-less op left (passes/fuse_ort_kernels.py)

    ort.InferenceSession(str(tmp_path / "fused.onnx"), providers=["CPUExecutionProvider"]).run(None, feeds)
    with pytest.raises(Exception, match="needs --target ort-cpu"):
        QuantConfig(fuse=True, target="qdq")
