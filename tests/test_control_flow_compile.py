"""A denoising loop exported as an ONNX Loop compiles like its unrolled form, or is refused in one line."""

import json
import warnings

import numpy as np
import onnx_ir as ir
import pytest
import torch

from qvla_compiler.cli import main
from ir_testing import rel_err, run_ort

STEPS, D, H, VOCAB, HORIZON, TOKENS = 4, 16, 32, 32, 8, 6


class _Mlp(torch.nn.Module):
    """x + fc2(gelu(fc1(norm(x))))."""

    def __init__(self):
        super().__init__()
        self.norm, self.fc1, self.fc2 = torch.nn.LayerNorm(D), torch.nn.Linear(D, H), torch.nn.Linear(H, D)

    def forward(self, x):
        return x + self.fc2(torch.nn.functional.gelu(self.fc1(self.norm(x))))


class _LoopPolicy(torch.nn.Module):
    """A token backbone conditioning an action head integrated by Euler steps in a scripted loop."""

    def __init__(self):
        super().__init__()
        self.embed, self.llm, self.head = torch.nn.Embedding(VOCAB, D), _Mlp(), _Mlp()
        self.register_buffer("steps", torch.tensor(STEPS))  # a buffer, so TorchScript keeps the loop (a Loop node)

    def forward(self, x_t, tokens):
        cond = self.llm(self.embed(tokens)).mean(dim=1, keepdim=True)
        n = int(self.steps)
        dt = 1.0 / n
        for i in range(n):
            t = 1.0 - i * dt
            x_t = x_t - dt * self.head(x_t + cond * t)
        return x_t


@pytest.fixture(scope="module")
def loop_onnx(tmp_path_factory):
    torch.manual_seed(0)
    folder = tmp_path_factory.mktemp("loop")
    path = folder / "loop.onnx"
    x, tokens = torch.randn(2, HORIZON, D), torch.randint(0, VOCAB, (2, TOKENS))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(torch.jit.script(_LoopPolicy().eval()), (x, tokens), str(path), dynamo=False, opset_version=18,
                          input_names=["x_t", "tokens"], output_names=["actions"],
                          dynamic_axes={"x_t": {0: "B"}, "tokens": {0: "B"}, "actions": {0: "B"}})
    assert "Loop" in [n.op_type for n in ir.load(path).graph]
    rng = np.random.default_rng(1)
    feeds = {"x_t": rng.standard_normal((32, HORIZON, D)).astype(np.float32),
             "tokens": rng.integers(0, VOCAB, (32, TOKENS)).astype(np.int64)}
    np.savez(folder / "calib.npz", **feeds)
    return path, folder / "calib.npz", feeds


def test_loop_body_linears_are_found_stepped_and_quantized(loop_onnx, tmp_path, capsys):
    path, calib, feeds = loop_onnx
    out, report = tmp_path / "out.onnx", tmp_path / "r.json"
    assert main([str(path), "--calib", str(calib), "-o", str(out), "--report", str(report)]) == 0
    r = json.loads(report.read_text())
    action = [l for l in r["layers"] if l["region"] == "action"]
    steps = {}  # the loop's two weights, each read by one linear per step
    for l in action:
        steps.setdefault(l["weight"], []).append(l["step"])
    assert len(steps) == 2 and all(sorted(s) == list(range(STEPS)) for s in steps.values()), steps
    assert len({l["node"] for l in r["layers"]}) == len(r["layers"])
    assert {l["role"] for l in action} == {"mlp"} and all(l["quantized"] and l["on_integer_kernel"] for l in action)
    assert r["census"]["linears"] == 2 * STEPS + 2 and r["census"]["selected"] == r["census"]["on_integer_kernel"] == 2 * STEPS + 2
    sample = {k: v[:4] for k, v in feeds.items()}
    assert rel_err(run_ort(ir.load(out), sample)[0], run_ort(ir.load(path), sample)[0]) < 0.1


def test_loop_with_a_trip_count_computed_at_run_time_is_one_line_exit_2(loop_onnx, tmp_path, capsys):
    path, calib, _ = loop_onnx
    model = ir.load(path)
    loop = next(n for n in model.graph if n.op_type == "Loop")
    shape = ir.node("Shape", [model.graph.inputs[0]], {"start": 0, "end": 1})  # steps = the batch size: known at run time only
    count = ir.node("Squeeze", [shape.outputs[0]])
    model.graph.insert_before(loop, [shape, count])
    loop.replace_input_with(0, count.outputs[0])
    dynamic = tmp_path / "dynamic.onnx"
    ir.save(model, dynamic)
    assert main([str(dynamic), "--calib", str(calib), "-o", str(tmp_path / "out.onnx")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("qvla-compile:"), err
    assert "holds 2 linears in its body with a trip count computed at run time" in err[0]
