"""Latency and memory at real size: LeRobot's full denoise graphs, qvla against ONNX Runtime's tools.

    python -m bench.real_latency [--workdir /tmp/qvla-real-graphs] [--graphs pi05-full-denoise,...]
                                 [--threads 1 2] [--rounds 20] [--out bench/results/real_latency]

from the repository root.

Inputs: the float graphs and 8-sample calibration buffers `python -m bench.real_graphs` leaves in
--workdir (random weights: speed and memory do not depend on them): the full-size denoise steps
(`--full`) and the whole sampling loops (`--graph loop`: backbone and every Euler step, at full width
and reduced depth, `bench/real_graphs/common.py::REDUCED`), where the LLM's linears run too. For
each graph:
- variants, built in WORKDIR/real_latency/: qvla W4A8 / W8A8 / W4A4 (`qvla-compile`, the default
  layout and target, the float remainder fused into ORT's kernels), W4A8 without that (`--no-fuse`), W4A8 with the other kept-float linears INT8 or INT4 weight-only (`--kept-float-weights
  int8` / `int4`: conditioning, state/action/time projections) and W4A8 with the float remainder weight-only (`--kept-float-weights int4
  --attention-weights int8 --prefer memory`), W4A8 in the `all` layout (`--layout all`: the action
  head's q/k/v/o too) and both for a VNNI CPU (`--cpu vnni`: each linear's kernel from that class's
  table), ORT `quantize_static` W8A8 QDQ (MinMax on the same buffer, per-channel,
  every MatMul, after `quant_pre_process`) and ORT `MatMulNBitsQuantizer` int4 (symmetric,
  accuracy level 4, blocks 32 and 128, after `quant_pre_process`, which makes the weights reached
  through a Transpose constant so the quantizer sees them); past 2 GB the baselines write external
  data. What each quantized: the weights in the file on an integer kernel in ORT's optimized graph
  (bench/baselines.py `ort_kernel_census`), of the float graph's linears with a constant weight;
- the peer runtime (with the optional extra `.[openvino]`): OpenVINO's CPU plugin at its default
  precision running the FP32 graph (`ov-fp32`), qvla's W4A8 built `--no-fuse` (`ov-qvla-w4a8-no-fuse`:
  ORT's contrib fusions are nothing to OpenVINO, which fuses for itself) and NNCF's int8 PTQ
  of the export (`nncf-int8`, bench/nncf_baseline.py on the same buffer and pre-processed graph;
  timed in ORT and, as `ov-nncf-int8`, in OpenVINO);
- latency: every variant's session called in turn on the same calibration sample, ORT's thread
  spinning off (runtime/latency.py), `--rounds` rounds after warm-up, at each `--threads`; the
  median's ratio to FP32 from the same run;
- memory: each variant in a fresh process (bench/memory.py): file bytes, session RSS, one call's growth;
- action error: each variant's output on the first `ERROR_SAMPLES` calibration samples against
  FP32 in ORT (relative sum |a - a_FP32| / sum |a_FP32|; calibration samples, random weights: a
  comparison between variants, not an accuracy figure);
- where the time goes: ORT's profiler at 1 thread, kernel time per call by category
  (`CATEGORIES`), for FP32 and qvla W4A8;
- the CPU's int8 features (VNNI, AMX-INT8), which decide the integer kernels' speed, recorded per
  graph with the command that measured it: results merge into --out graph by graph, so graphs
  measured in different runs (machines) each keep theirs, and ratios are only ever within a graph.
Where a deployment fixes an input (GR00T's embodiment id, `FIXED_INPUTS`), a `qvla-w4a8-fixed`
variant compiles with `--fix-input NAME=VALUE` at the first calibration sample's value (a copy of the
buffer holding that value in every sample): the per-embodiment weights fold into ordinary linears.
When the variants' files would not fit in memory at once (file bytes x 1.5 above MemAvailable),
each is timed against FP32 alone and the result says so. `--build-only` builds the variants and
measures nothing (so the timing can run later on an otherwise idle machine).
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import logging
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quant_pre_process, quantize_static
from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

from bench.baselines import BufferReader, ort_kernel_census
from bench.memory import file_bytes
from bench.stage_latency import profile_ops
from qvla_compiler.core.atomic import atomic_path
from bench.timing import RUNS, cell, cpu_record, measure, others_cores, protocol_text
from qvla_compiler.runtime.latency import describe_cpu, model_runner

REPO = Path(__file__).resolve().parents[1]
POLICIES = ("pi05", "pi0", "smolvla", "groot")
GRAPHS = (*(f"{p}-full-denoise" for p in POLICIES), *(f"{p}-reduced-loop" for p in POLICIES))
QVLA = {"qvla-w4a8": ["--bits", "w4a8"], "qvla-w8a8": ["--bits", "w8a8"], "qvla-w4a4": ["--bits", "w4a4"],
        # the conditioning / projection linears the layout leaves float, INT8 / INT4 weight-only (MatMulNBits)
        "qvla-w4a8-kf8": ["--bits", "w4a8", "--kept-float-weights", "int8"],
        "qvla-w4a8-kf4": ["--bits", "w4a8", "--kept-float-weights", "int4"],
        # every linear quantized, the action head's q/k/v/o too (ATM and OHB active)
        "qvla-w4a8-all": ["--bits", "w4a8", "--layout", "all"],
        # for a CPU with VNNI: each linear's kernel from that class's table (--cpu vnni), full-range int8
        "qvla-w4a8-vnni": ["--bits", "w4a8", "--cpu", "vnni"],
        "qvla-w4a8-all-vnni": ["--bits", "w4a8", "--layout", "all", "--cpu", "vnni"],
        # without the fusions of the float remainder into ORT's contrib kernels (the default fuses)
        "qvla-w4a8-no-fuse": ["--bits", "w4a8", "--no-fuse"],
        # the float remainder weight-only too, INT4 kept 4-bit in memory: qvla's memory-first build
        "qvla-w4a8-memory": ["--bits", "w4a8", "--kept-float-weights", "int4", "--attention-weights", "int8",
                             "--prefer", "memory"]}
CATEGORIES = {
    "integer linears": {"MatMulIntegerToFloat", "MatMulNBits", "QLinearMatMul", "MatMulInteger", "DynamicQuantizeLinear",
                        "QuantizeLinear", "DequantizeLinear", "DynamicQuantizeMatMul", "QGemm"},
    "float linears": {"MatMul", "Gemm"},
    "attention core": {"FusedMatMul", "Softmax", "Attention", "MultiHeadAttention", "GroupQueryAttention"},
    "norms": {"LayerNormalization", "SimplifiedLayerNormalization", "SkipSimplifiedLayerNormalization",
              "SkipLayerNormalization", "RMSNormalization", "ReduceMean", "Pow", "Sqrt", "Reciprocal"},
    "shaping": {"Transpose", "Reshape", "Expand", "Concat", "Slice", "Gather", "Unsqueeze", "Squeeze", "Split",
                "Shape", "Tile", "Where", "ScatterND", "GatherND"},
}
INT4_BLOCKS = (32, 128)  # ORT MatMulNBits baselines
# OpenVINO rows: name -> the variant whose file OpenVINO's CPU plugin runs
# (qvla's `--no-fuse` build: the fused one holds ORT contrib ops OpenVINO's ONNX reader may not convert,
# com.microsoft.RotaryEmbedding on pi0.5)
OPENVINO_VARIANTS = {"ov-fp32": "fp32", "ov-qvla-w4a8-no-fuse": "qvla-w4a8-no-fuse", "ov-nncf-int8": "nncf-int8"}
ERROR_SAMPLES = 4
ORT_VARIANTS = ("ort-static-w8a8", *(f"ort-int4-b{b}" for b in INT4_BLOCKS))
# inputs a deployment fixes, per graph: folded by `--fix-input` in the qvla-w4a8-fixed variant
FIXED_INPUTS = {"groot-full-denoise": ("embodiment_id",), "groot-reduced-loop": ("embodiment_id",)}
_BIG = 2**31 - 2**26  # protobuf's 2 GB limit, with room for the graph itself


def log(msg: str) -> None:
    print(f"[real-latency {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def export_command(graph: str) -> str:
    """The bench.real_graphs command that leaves ``graph`` (POLICY-SCALE-KIND) in the workdir."""
    policy, scale, kind = graph.rsplit("-", 2)
    return f"python -m bench.real_graphs --policy {policy} " + ("--full" if scale == "full" else f"--graph {kind}")


def _pre_process(fp32: Path, work: Path) -> Path:
    """ORT's quant_pre_process, as its docs ask before quantizing. Where its symbolic shape inference
    fails on the graph, the same with `skip_symbolic_shape=True` (ONNX shape inference and ORT's
    optimizer only); the note beside the file says which ran."""
    pre = work / f"{fp32.stem}.pre.onnx"
    if not pre.exists():
        big = file_bytes(fp32) > _BIG
        kwargs = dict(save_as_external_data=big, all_tensors_to_one_file=True,
                      external_data_location=f"{pre.name}.data" if big else None)
        try:
            quant_pre_process(str(fp32), str(pre), **kwargs)
            note = "quant_pre_process"
        except Exception as exc:  # symbolic_shape_infer raises plain TypeErrors on some exports
            log(f"quant_pre_process failed ({type(exc).__name__}: {exc}); again with skip_symbolic_shape=True")
            quant_pre_process(str(fp32), str(pre), skip_symbolic_shape=True, **kwargs)
            note = f"quant_pre_process(skip_symbolic_shape=True): symbolic shape inference failed ({type(exc).__name__})"
        pre.with_suffix(".txt").write_text(note + "\n")
    return pre


def _pre_note(work: Path, fp32: Path) -> str:
    note = work / f"{fp32.stem}.pre.txt"
    return note.read_text().strip() if note.exists() else "quant_pre_process"


def fixed_buffer(calib: Path, names: tuple[str, ...], work: Path) -> tuple[Path, list[str]]:
    """A copy of the buffer whose `names` hold their first sample's value in every sample, and the
    matching --fix-input arguments."""
    path = work / f"{calib.stem}.fixed.npz"
    current = path.exists() and path.stat().st_mtime >= calib.stat().st_mtime  # a rewrite would rebuild the variant
    with np.load(calib) as data:  # an npz reads an array only when asked for it
        firsts = {name: data[name][:1] for name in names}
        if not current:
            arrays = {k: np.broadcast_to(firsts[k], data[k].shape).copy() if k in firsts else data[k] for k in data.files}
            with atomic_path(path, suffix=".npz") as tmp:
                np.savez(tmp, **arrays)
    flags = [f for name, first in firsts.items()
             for f in ("--fix-input", f"{name}={','.join(str(v) for v in first.reshape(-1).tolist())}")]
    return path, flags


def _timed_build(path: Path, build, what: str) -> float | None:
    """Run ``build()`` unless ``path`` exists; the seconds it took, kept beside the file
    (PATH.build.json) so a later run that reuses the file still reports them."""
    record = path.with_name(path.name + ".build.json")
    if path.exists():
        return json.loads(record.read_text())["seconds"] if record.exists() else None
    start = time.perf_counter()
    if build() is False:
        return None
    seconds = round(time.perf_counter() - start, 1)
    record.write_text(json.dumps({"what": what, "seconds": seconds, "date": time.strftime("%Y-%m-%d")}) + "\n")
    return seconds


def qvla_variants(fp32: Path, calib: Path, work: Path, fixed: tuple[str, ...]) -> dict[str, list[str]]:
    """{name: qvla-compile arguments after the model}."""
    out = {name: ["--calib", str(calib), *flags] for name, flags in QVLA.items()}
    if fixed:
        buffer, flags = fixed_buffer(calib, fixed, work)
        out["qvla-w4a8-fixed"] = ["--calib", str(buffer), "--bits", "w4a8", *flags]
    return out


def build_variants(fp32: Path, calib: Path, work: Path, fixed: tuple[str, ...] = (),
                   only: set[str] | None = None, failures: dict[str, str] | None = None) -> dict[str, dict]:
    """{name: {path, command or settings, build_seconds}} for every variant (those in `only`, if
    given); existing files are reused (with the seconds their build took, from PATH.build.json).
    A build that fails (a tool's error, out of memory) is left out, its reason in `failures`."""
    failures = {} if failures is None else failures
    wanted = lambda name: only is None or name in only  # noqa: E731
    work.mkdir(parents=True, exist_ok=True)
    out: dict[str, dict] = {"fp32": {"path": fp32}}
    for name, args in qvla_variants(fp32, calib, work, fixed).items():
        if not wanted(name):
            continue
        path = work / f"{fp32.stem}.{name}.onnx"
        cmd = ["qvla-compile", str(fp32), *args, "-o", str(path), "--report", str(path.with_suffix(".report.json"))]

        def compile_variant(cmd=cmd, name=name):
            log(shlex.join(cmd))
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                failures[name] = f"qvla-compile exit {done.returncode}: {done.stderr.strip()[-300:]}"
                log(f"{name} skipped: {failures[name]}")
                return False

        seconds = _timed_build(path, compile_variant, shlex.join(cmd))
        if path.exists():
            out[name] = {"path": path, "command": shlex.join(cmd), "build_seconds": seconds}
    # quant_pre_process once for every ORT baseline (its time goes to the first one built)
    pre_processed = functools.cache(lambda: _pre_process(fp32, work))
    path = work / f"{fp32.stem}.ort-static-w8a8.onnx"

    def static(path=path):
        log(f"ORT quantize_static on {fp32.name}")
        src = pre_processed()
        names = [i.name for i in onnx.load(str(src), load_external_data=False).graph.input]
        quantize_static(str(src), str(path), BufferReader(calib, names), quant_format=QuantFormat.QDQ, per_channel=True,
                        op_types_to_quantize=["MatMul"], activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, use_external_data_format=file_bytes(src) > _BIG)

    if wanted("ort-static-w8a8"):
        built = _timed_build(path, static, "ort quantize_static")
        out["ort-static-w8a8"] = {"path": path, "settings": f"{_pre_note(work, fp32)}; quantize_static QDQ "
                                  "per-channel QInt8/QInt8 MinMax, MatMul", "build_seconds": built}
    for block in INT4_BLOCKS:
        if not wanted(f"ort-int4-b{block}"):
            continue
        path = work / f"{fp32.stem}.ort-int4-b{block}.onnx"

        def int4(path=path, block=block):
            logging.getLogger("onnxruntime.quantization.matmul_nbits_quantizer").setLevel(logging.WARNING)
            log(f"ORT MatMulNBits block {block} on {fp32.name}")
            src = pre_processed()
            q = MatMulNBitsQuantizer(onnx.load(str(src)), bits=4, block_size=block, is_symmetric=True,
                                     accuracy_level=4, op_types_to_quantize=("MatMul",))
            q.process()
            q.model.save_model_to_file(str(path), use_external_data_format=file_bytes(src) > _BIG)

        built = _timed_build(path, int4, f"ort MatMulNBits block {block}")
        out[f"ort-int4-b{block}"] = {"path": path, "settings": f"{_pre_note(work, fp32)}; MatMulNBitsQuantizer int4 "
                                     f"symmetric block {block} accuracy_level 4", "build_seconds": built}
    if _has_openvino() and (wanted("nncf-int8") or wanted("ov-nncf-int8")):
        path = work / f"{fp32.stem}.nncf-int8.onnx"

        cmd = [sys.executable, "-m", "bench.nncf_baseline", str(fp32.resolve()), "--calib", str(calib.resolve()),
               "-o", str(path.resolve())]

        def nncf(path=path, cmd=cmd):  # its own process: where it runs out of memory, only this variant is lost
            log(f"NNCF int8 PTQ of {fp32.name}")
            done = subprocess.run([*cmd, "--pre-processed", str(pre_processed().resolve())], cwd=REPO,
                                  capture_output=True, text=True)
            if done.returncode != 0:
                why = "killed (out of memory?)" if done.returncode < 0 else done.stderr.strip()[-300:]
                failures["nncf-int8"] = f"bench/nncf_baseline.py exit {done.returncode}: {why}"
                log(f"nncf-int8 skipped: {failures['nncf-int8']}")
                return False

        built = _timed_build(path, nncf, "nncf.quantize")
        if path.exists():
            out["nncf-int8"] = {"path": path, "settings": f"{_pre_note(work, fp32)}; nncf.quantize int8 TRANSFORMER, "
                                "the whole buffer", "build_seconds": built}
    if _has_openvino():
        out.update({name: {"path": out[base]["path"], "runtime": "openvino"} for name, base in OPENVINO_VARIANTS.items()
                    if base in out and wanted(name)})
    return out


def _has_openvino() -> bool:
    return all(importlib.util.find_spec(m) is not None for m in ("openvino", "nncf"))


def float_linears(path: Path) -> int:
    """Distinct weights of the float graph's MatMul/Gemm nodes (an initializer, directly or via a
    Transpose): unrolled steps sharing a weight count once, as the census counts weights."""
    g = onnx.load(str(path), load_external_data=False).graph
    inits = {i.name for i in g.initializer}
    transposed = {n.output[0] for n in g.node if n.op_type == "Transpose" and n.input[0] in inits}
    source = {n.output[0]: n.input[0] for n in g.node if n.op_type == "Transpose" and n.input[0] in inits}
    return len({source.get(n.input[1], n.input[1]) for n in g.node if n.op_type in ("MatMul", "Gemm")
                and len(n.input) > 1 and (n.input[1] in inits or n.input[1] in transposed)})


def profile_split(path: Path, feed: dict, reps: int) -> dict:
    prof = profile_ops(path, feed, reps)
    split = dict.fromkeys([*CATEGORIES, "elementwise and other"], 0.0)
    for op, us in prof["by_op_us"].items():
        cat = next((c for c, ops in CATEGORIES.items() if op in ops), "elementwise and other")
        split[cat] += us / 1e3
    return {"ms_per_call": round(prof["us_per_call"] / 1e3, 2), "split_ms": {k: round(v, 2) for k, v in split.items()},
            "top_ops_ms": {k: round(v / 1e3, 2) for k, v in list(prof["by_op_us"].items())[:8]}}


def session_memory(path: Path, calib: Path, runtime: str = "onnxruntime") -> dict:
    done = subprocess.run([sys.executable, str(REPO / "bench" / "memory.py"), str(path), "--child", "--feeds", str(calib),
                           "--runtime", runtime],
                          check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _mem_available() -> int:
    for line in open("/proc/meminfo"):
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    return 0


def measure_graph(fp32: Path, calib: Path, work: Path, threads: list[int], rounds: int,
                  fixed: tuple[str, ...] = (), only: set[str] | None = None, runs: int = RUNS) -> dict:
    failures: dict[str, str] = {}
    variants = build_variants(fp32, calib, work, fixed, only, failures)
    with np.load(calib) as data:
        samples = [{k: data[k][i:i + 1] for k in data.files} for i in range(min(ERROR_SAMPLES, len(data[data.files[0]])))]
    feed = samples[0]
    models = {n: (v["path"], v.get("runtime", "onnxruntime")) for n, v in variants.items()}
    rows = {}
    for name, v in variants.items():
        census = ort_kernel_census(v["path"]) if name != "fp32" and "runtime" not in v else None
        rows[name] = {k: (str(x) if isinstance(x, Path) else x) for k, x in v.items()}
        rows[name].update(file_mb=round(file_bytes(v["path"]) / 2**20, 1), census=census)
        log(f"memory of {name}")
        try:
            rows[name]["memory"] = session_memory(v["path"], calib, models[name][1])
        except subprocess.CalledProcessError as exc:  # the runtime cannot load it: a result, not a crash
            failures[name] = f"{models[name][1]} cannot load it: {exc.stderr.strip().splitlines()[-1][-300:]}"
            log(f"{name} dropped: {failures[name]}")
            del rows[name], models[name]
    variants = {n: v for n, v in variants.items() if n in rows}
    together = 1.5 * sum(file_bytes(path) for path, _ in models.values()) < _mem_available()
    log(f"action error on {len(samples)} calibration samples")
    reference = model_outputs(models["fp32"], samples)
    for name in variants:
        got = model_outputs(models[name], samples)
        rows[name]["error_relative"] = round(float(np.abs(got - reference).sum() / np.abs(reference).sum()), 5)
    def sessions(names, t):
        return {n: functools.partial(model_runner(models[n][0], t, models[n][1]), feed) for n in names}

    log(f"timing at {threads} thread(s), {'all variants together' if together else 'each against FP32'}")
    if together:
        timed = measure(lambda t: sessions(models, t), "fp32", threads, runs, rounds, log=log)
        timing, rounds_ms, warnings = timed["rows"], timed["runs"], [timed["busy_warning"]]
    else:
        timing, rounds_ms, warnings = {t: {"fp32": None} for t in threads}, {}, []
        for name in variants:
            if name != "fp32":
                pair = measure(lambda t, name=name: sessions(("fp32", name), t), "fp32", threads, runs, rounds, log=log)
                for t in threads:
                    timing[t][name], timing[t]["fp32"] = pair["rows"][t][name], pair["rows"][t]["fp32"]
                rounds_ms[name], timed = pair["runs"], pair
                warnings.append(pair["busy_warning"])
    profiles = {n: profile_split(variants[n]["path"], feed, max(3, rounds // 4)) for n in ("fp32", "qvla-w4a8", "qvla-w4a8-all-vnni")
                if n in variants}
    every = [*QVLA, *(["qvla-w4a8-fixed"] if fixed else []), *ORT_VARIANTS, "nncf-int8", *OPENVINO_VARIANTS]
    return {"float_linears": float_linears(fp32), "variants": rows, "latency": timing, "timed_together": together,
            "protocol": timed["protocol"], "busy_warning": next(filter(None, warnings), None), "rounds_ms": rounds_ms,
            "profile_1t": profiles, "feed": "the first calibration sample",
            "not_run": [n for n in every if n not in variants and n not in failures], "build_failures": failures}


def model_outputs(model: tuple[Path, str], samples: list[dict]) -> np.ndarray:
    """The first output of `model` (path, runtime) on each sample, concatenated (one session, 1 thread)."""
    run = model_runner(model[0], 1, model[1])
    return np.concatenate([np.asarray(run(sample)) for sample in samples])


def render(result: dict) -> str:
    lines = ["# Latency and memory at real size (ONNX Runtime CPU, random weights)", "",
             "Latency: ratio to FP32 in the same run [its interval, where the graph was timed by bench/timing.py's "
             "protocol] (median ms in brackets); each "
             "graph states the run and CPU that measured it, and ratios compare only within a graph. "
             "Session MB: resident memory a fresh process gains creating the session. Quantized: weights on an "
             "integer kernel in ORT's optimized graph / linears of the float graph with a constant weight. "
             "`ov-*` rows run in OpenVINO's CPU plugin (default precision), the rest in ORT. Error: relative "
             f"sum |a - a_FP32| / sum |a_FP32| on the first {ERROR_SAMPLES} calibration samples.", ""]
    for graph, g in result["graphs"].items():
        run, threads = g["run"], [int(t) for t in g["latency"]]
        cpu = describe_cpu(run["cpu"]) + (f", class {run['cpu']['class']}" if run["cpu"].get("class") else "")
        lines += [f"## {graph}", "", f"Command: `{run['command']}`; CPU {cpu}; onnxruntime "
                  f"{run['onnxruntime']}; " + (f"{run['runs']} runs x " if run.get("runs") else "") + f"{run['rounds']} rounds"
                  + (f"; {run['date']}" if run.get("date") else "") + ".", ""]
        if g.get("protocol"):
            runs = g["rounds_ms"] if g["timed_together"] else {f"{n} {t}": r for n, by in g["rounds_ms"].items()
                                                              for t, r in by.items()}
            lines += [protocol_text(g["protocol"], others_cores(runs), g.get("busy_warning")), ""]
        lines += ["| variant | " + " | ".join(f"latency {t}T" for t in threads)
                  + " | file MB | session MB | quantized | error | build s |", "|---" * (len(threads) + 6) + "|"]
        for name, row in g["variants"].items():
            lat = []
            for t in threads:
                x = g["latency"][str(t)].get(name)
                if x is None:
                    lat.append("-")
                    continue
                ratio = cell(x, 3) if x.get("vs") not in (None, name) else f"{x.get('ratio', 1.0):.3g}"
                lat.append(f"{ratio} ({x['median_ms']:.0f} ms)")
            q = "-" if row["census"] is None else f"{row['census']['weights_on_integer_kernel']}/{g['float_linears']}"
            built = "-" if row.get("build_seconds") is None else f"{row['build_seconds']:.0f}"
            error = "-" if row.get("error_relative") is None else f"{row['error_relative']:.4f}"
            lines.append(f"| {name} | " + " | ".join(lat) + f" | {row['file_mb']} | {row['memory']['session_mb']} | {q} "
                         f"| {error} | {built} |")
        built = sorted({row["settings"] for row in g["variants"].values() if row.get("settings")})
        lines += ["", "ORT baselines built with: " + "; ".join(f"`{b}`" for b in built) + "." if built else ""]
        lines += ["", "Kernel time per call at 1 thread, ms (ORT profiler): "
                  + "; ".join(f"**{n}** {p['ms_per_call']}: " + ", ".join(f"{k} {v}" for k, v in p["split_ms"].items())
                              for n, p in g["profile_1t"].items()), ""]
        for name, why in g.get("build_failures", {}).items():
            lines += [f"Left out: {name} ({why}).", ""]
        if g.get("not_run"):
            lines += ["Not built in this run (`--variants`): " + ", ".join(g["not_run"]) + ".", ""]
        if not g["timed_together"]:
            lines += ["Timed each variant against FP32 alone (all of them would not fit in memory at once).", ""]
    for graph in result.get("skipped", []):
        lines += [f"- {graph}: skipped ({result['skipped'][graph]})"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "qvla-real-graphs")
    p.add_argument("--graphs", default=",".join(GRAPHS))
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--rounds", type=int, default=20, help="rounds a run (default 20)")
    p.add_argument("--runs", type=int, default=RUNS, help=f"runs of fresh sessions per thread count (default {RUNS})")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "real_latency")
    p.add_argument("--build-only", action="store_true", help="build the variants, measure nothing")
    p.add_argument("--variants", help="comma-separated variants to build and time (default: all; FP32 always)")
    args = p.parse_args(argv)
    only = set(args.variants.split(",")) if args.variants else None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    run = {"command": shlex.join(["python", "-m", "bench.real_latency", *(argv if argv is not None else sys.argv[1:])]),
           "cpu": cpu_record(), "onnxruntime": onnxruntime.__version__, "runs": args.runs, "rounds": args.rounds,
           "date": time.strftime("%Y-%m-%d")}
    previous = args.out.with_suffix(".json")
    result = json.loads(previous.read_text()) if previous.exists() and not args.build_only else {"graphs": {}}
    result = {"graphs": result["graphs"], "skipped": {}}
    for graph in args.graphs.split(","):
        fp32, calib = args.workdir / f"{graph}.onnx", args.workdir / f"{graph}.calib.npz"
        fixed = FIXED_INPUTS.get(graph, ())
        if not fp32.exists() or not calib.exists():
            result["skipped"][graph] = f"{fp32} not found: run {export_command(graph)} --workdir {args.workdir} first"
            log(result["skipped"][graph])
            continue
        if args.build_only:
            build_variants(fp32, calib, args.workdir / "real_latency", fixed, only)
            continue
        g = measure_graph(fp32, calib, args.workdir / "real_latency", args.threads, args.rounds, fixed, only, args.runs)
        result["graphs"][graph] = {**json.loads(json.dumps(g, default=str)), "run": run}
        args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")  # after each graph: partial results kept
        args.out.with_suffix(".md").write_text(render(result))
    if args.build_only:
        return 0
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(render(result))
    log(f"wrote {args.out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
