"""The graph-variant corpus (issue 18, item 2): every model of tests/fixtures/variants.py x bits
{w4a8, w8a8, w4a4, w4a16} x target {ort-cpu, qdq} through the qvla-compile command line.

A case passes iff EITHER the CLI exits 0 and
  - every linear in the report has the (role, region) of the generator's inventory, and every
    inventoried linear is in the report (matched by module path: the report's `node` names a node
    of the input graph, whose dynamo name scope / TorchScript node name gives its module),
  - census complete: with --target ort-cpu every selected linear is on an integer kernel,
  - the output model runs in ONNX Runtime and its actions are within BOUNDS[bits] of the float
    model's (relative error of the action update, see `action_error`),
  - with --target qdq its integer weights equal those of the same bits' ort-cpu output,
OR it exits 2 with exactly one line on stderr (the one-line refusal naming what is unsupported).
Exit 1, exit 3, any other exit code or an exception escaping `main` fail.

The CLI runs in-process (`qvla_compiler.cli.main`) with file descriptors 1 and 2 redirected, so
stderr is what a user's terminal would show, ONNX Runtime's C++ log lines included.
The full matrix is `pytest -m slow tests/test_variant_corpus.py` (test_corpus_matrix, every case);
test_corpus_slice runs the SLICE below by default. QVLA_CORPUS_LOG=FILE appends a JSON line per case.
Exports are cached in pytest's cache dir (.pytest_cache/d/qvla_variants), keyed by the export code.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
import onnx
import onnx_ir as ir
import onnxruntime as ort
import pytest
import variants

from qvla_compiler.core.float_types import has_float_type

BITS = ("w4a8", "w8a8", "w4a4", "w4a16")
TARGETS = ("ort-cpu", "qdq")
# Relative error of the action update (see action_error) allowed per bits: generous, these are
# random tiny models on an 8-sample buffer; the check is for broken graphs, not for accuracy.
BOUNDS = {"w8a8": 0.05, "w4a8": 0.15, "w4a16": 0.1, "w4a4": 0.5}
VARIANTS = variants.corpus()
BY_NAME = {v.name: v for v in VARIANTS}


def _slice() -> list[str]:
    """The default run's slice: at most six models (attention has six values) chosen by a greedy
    set cover of the axis values (ties: corpus order)."""
    chosen, seen = [], set()
    pool = [v for v in VARIANTS if not v.ort_optimized]
    while len(chosen) < 6:
        best = max(pool, key=lambda v: (len(set(v.axes().items()) - seen), -VARIANTS.index(v)))
        if not set(best.axes().items()) - seen:
            break
        chosen.append(best)
        seen |= set(best.axes().items())
    return [v.name for v in chosen]


SLICE = _slice()
# In the slice each model runs one bits with both targets (the qdq case compares its integers with
# the ort-cpu case's output); together the models run every bits.
SLICE_CASES = {name: [(BITS[i % len(BITS)], t) for t in TARGETS] for i, name in enumerate(SLICE)}


# Defects the corpus found and this tree does not fix yet, by class (docs/io-contract.md, "What goes in"): each
# case of a class is an expected failure, strict in the default slice (a fix makes it XPASS and
# the slice fails until the entry goes), not strict in the slow matrix (a class may hold cases
# that pass).
KNOWN_DEFECTS: tuple = ()


def _cases(slice_only: bool):
    out = []
    for v in VARIANTS:
        for bits in BITS:
            for target in TARGETS:
                if slice_only and (bits, target) not in SLICE_CASES.get(v.name, []):
                    continue
                reasons = [why for match, why in KNOWN_DEFECTS if match(v, bits, target)]
                marks = [pytest.mark.xfail(reason="; ".join(reasons), strict=slice_only)] if reasons else []
                out.append(pytest.param(v.name, bits, target, id=f"{v.name}-{bits}-{target}", marks=marks))
    return out


# ---------------------------------------------------------------------------------------------
# Building (cached) and compiling (once per session per case)


@pytest.fixture(scope="session")
def corpus_root(request, tmp_path_factory) -> Path:
    cache = getattr(request.config, "cache", None)
    return Path(cache.mkdir("qvla_variants")) if cache is not None else tmp_path_factory.mktemp("qvla_variants")


@pytest.fixture(scope="session")
def compiled(corpus_root, tmp_path_factory):
    """compiled(name, bits, target) -> CliRun; each case compiles once per session (the qdq case
    reuses the ort-cpu case's output for the integer comparison)."""
    out_dir = tmp_path_factory.mktemp("corpus_out")
    runs: dict = {}

    def get(name: str, bits: str, target: str) -> CliRun:
        key = (name, bits, target)
        if key not in runs:
            built = variants.build(BY_NAME[name], corpus_root)
            folder = out_dir / f"{name}-{bits}-{target}"
            runs[key] = run_cli(built, bits, target, folder)
        return runs[key]

    return get


@dataclasses.dataclass
class CliRun:
    built: variants.Built
    bits: str
    target: str
    code: int | None  # None: an exception escaped main
    stderr: str
    stdout: str
    error: str | None  # the escaped exception's traceback
    output: Path
    report: dict | None
    seconds: float
    debug_traceback: str | None = None  # exit 1: the traceback of the same run with --debug

    def last_line(self) -> str:
        if self.error:
            return self.error.strip().splitlines()[-1]
        lines = self.stderr.strip().splitlines()
        return lines[-1] if lines else ""

    def last_frame(self) -> str:
        """The traceback's innermost frame ('File ..., line N, in f'), and the innermost one in
        qvla's own code when that is another."""
        text = self.error or self.debug_traceback
        if not text:
            return ""
        frames = [l.strip() for l in text.splitlines() if l.strip().startswith("File ")]
        if not frames:
            return ""
        own = [f for f in frames if "/work/" in f or "qvla_compiler" in f and "site-packages" not in f]
        own = [f for f in own if "test_variant_corpus" not in f]
        short = lambda f: f.replace(str(Path(__file__).parents[1]) + "/", "")  # noqa: E731
        if own and own[-1] != frames[-1]:
            return f"{short(own[-1])} -> {short(frames[-1])}"
        return short(frames[-1])


@contextlib.contextmanager
def _captured_fds():
    """Redirect fds 1 and 2 (Python's and C++'s writes) to temp files; yields a dict filled on exit."""
    import sys

    got = {}
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    files = {fd: tempfile.TemporaryFile(mode="w+b") for fd in (1, 2)}
    sys.stdout.flush(), sys.stderr.flush()
    for fd, f in files.items():
        os.dup2(f.fileno(), fd)
    try:
        yield got
    finally:
        sys.stdout.flush(), sys.stderr.flush()
        for fd in (1, 2):
            os.dup2(saved[fd], fd)
            os.close(saved[fd])
            files[fd].seek(0)
            got[fd] = files[fd].read().decode(errors="replace")
            files[fd].close()


def run_cli(built: variants.Built, bits: str, target: str, folder: Path, debug: bool = False) -> CliRun:
    import sys

    from qvla_compiler.cli import main

    folder.mkdir(parents=True, exist_ok=True)
    out, report = folder / "out.onnx", folder / "report.json"
    argv = [str(built.model), "--calib", str(built.calib), "-o", str(out), "--bits", bits, "--target", target,
            "--report", str(report)] + (["--debug"] if debug else [])
    code, error = None, None
    start = time.perf_counter()
    # pytest's own capture replaced sys.stdout/err with objects that are not fds 1/2: point
    # Python's streams at the real fds for the duration
    old = sys.stdout, sys.stderr
    with _captured_fds() as got:
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", closefd=False)
        try:
            code = main(argv)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:  # noqa: BLE001  (a traceback is the finding)
            error = traceback.format_exc()
        finally:
            sys.stdout.flush(), sys.stderr.flush()
            sys.stdout, sys.stderr = old
    seconds = time.perf_counter() - start
    rep = json.loads(report.read_text()) if report.exists() else None
    result = CliRun(built, bits, target, code, got[2], got[1], error, out, rep, seconds)
    if code == 1 and "--debug" in got[2] and not debug:
        # the one-line internal error hides where it happened: run again for the traceback
        again = run_cli(built, bits, target, folder / "debug", debug=True)
        result.debug_traceback = again.stderr if "Traceback" in again.stderr else again.error
    return result


# ---------------------------------------------------------------------------------------------
# Checks


def module_paths(model_path: Path) -> dict[str, str]:
    """{node name: module path} of the input graph's MatMul/Gemm nodes: the dynamo exporter's
    name scopes (the innermost module), else TorchScript's '/a/b.0/c/MatMul' node name."""
    proto = onnx.load(str(model_path), load_external_data=False)
    out = {}
    for node in proto.graph.node:
        if node.op_type not in ("MatMul", "Gemm"):
            continue
        meta = {p.key: p.value for p in node.metadata_props}
        scopes = meta.get("pkg.torch.onnx.name_scopes")
        if scopes:
            names = [s for s in json.loads(scopes.replace("'", '"')) if s]
            path = names[-2] if len(names) >= 2 else None
        elif node.name.startswith("/"):
            path = variants.module_path_of_name(node.name)
        else:
            path = None
        out[node.name] = path
    return out


def role_problems(run: CliRun) -> list[str]:
    inventory = run.built.inventory()
    paths = module_paths(run.built.model)
    problems, seen = [], set()
    for layer in run.report["layers"]:
        path = paths.get(layer["node"])
        if path is None:
            problems.append(f"report layer {layer['name']} (node {layer['node']}) is not a MatMul/Gemm of the input "
                            "graph with a module path")
            continue
        seen.add(path)
        want = inventory.get(path)
        if want is None:
            problems.append(f"{path} (node {layer['node']}) is not a linear of the model")
        elif (layer["role"], layer["region"]) != want:
            problems.append(f"{path}: {layer['role']}/{layer['region']}, expected {want[0]}/{want[1]}")
    missing = sorted(set(inventory) - seen)
    if missing:
        problems.append(f"linears not found: {', '.join(missing)}")
    return problems


def _run_model(path: Path, feeds: dict[str, np.ndarray], batch: int | None, level=None) -> np.ndarray:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    if level is not None:
        so.graph_optimization_level = level
    try:
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception:  # noqa: BLE001
        if not has_float_type(ir.load(str(path)), ir.DataType.BFLOAT16):
            raise
        # ORT's CPU provider has no bfloat16 DequantizeLinear (nor MatMul/Add): a bfloat16 --target qdq
        # output runs as its exact float32 copy, the session the compiler's own probes use
        from qvla_compiler.core.probes import make_session

        sess = make_session(ir.load(str(path)), threads=1, level=level or ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
    n = next(iter(feeds.values())).shape[0]
    step = batch or n
    run = _run_bfloat16 if any("bfloat16" in i.type for i in sess.get_inputs() + sess.get_outputs()) else \
        (lambda sess, f: sess.run(None, f)[0])
    outs = [run(sess, {k: a[s:s + step] for k, a in feeds.items()}) for s in range(0, n, step)]
    return np.concatenate(outs).astype(np.float32)


def _run_bfloat16(sess, feeds: dict[str, np.ndarray]) -> np.ndarray:
    """ORT's Python API neither takes nor returns ml_dtypes.bfloat16 arrays: bind OrtValues over
    their 2-byte bits, the output into a buffer shaped like the noise (actions are)."""
    import ml_dtypes

    def value(a):
        if a.dtype == ml_dtypes.bfloat16:
            return ort.OrtValue.ortvalue_from_numpy_with_onnx_type(np.ascontiguousarray(a).view(np.uint16),
                                                                   onnx.TensorProto.BFLOAT16)
        return ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(a))

    binding = sess.io_binding()
    for name, a in feeds.items():
        binding.bind_ortvalue_input(name, value(a))
    out = sess.get_outputs()[0]
    shape = feeds["noise"].shape
    if out.type == "tensor(bfloat16)":
        buf = np.empty(shape, np.uint16)
        binding.bind_ortvalue_output(out.name, ort.OrtValue.ortvalue_from_numpy_with_onnx_type(buf, onnx.TensorProto.BFLOAT16))
        sess.run_with_iobinding(binding)
        return buf.view(ml_dtypes.bfloat16).astype(np.float32)
    binding.bind_output(out.name)
    sess.run_with_iobinding(binding)
    return binding.copy_outputs_to_cpu()[0]


def reference_actions(built: variants.Built) -> tuple[np.ndarray, str]:
    """The float model's actions in ORT on the held-out inputs, or torch's if ORT cannot run it."""
    feeds, torch_ref = built.eval_inputs()
    try:
        return _run_model(built.model, feeds, built.variant.fixed_batch), "ort"
    except Exception:  # noqa: BLE001  (e.g. no CPU kernel for a bfloat16 op)
        return torch_ref, "torch"


def action_error(got: np.ndarray, ref: np.ndarray, noise: np.ndarray) -> float:
    """||got - ref|| / ||ref - noise||: relative to the update the policy adds to the noise (the
    noise itself passes through the Euler chain exactly and would dilute a plain relative error);
    the compiler's own measure (--error-budget)."""
    from qvla_compiler.mixed_precision import relative_action_error

    return relative_action_error([got], [ref], noise.astype(np.float32))


def integer_weights(path: Path) -> dict[tuple, str]:
    """{(shape, sha1 of the int16 values): kernel} of every integer weight of a compiled model, as
    (K, N) signed integers: a DequantizeLinear's constant input (qdq), MatMulIntegerToFloat's B
    (directly or through a Cast of an INT4 constant), MatMulNBits' packed B (decoded)."""
    model = ir.load(str(path))
    out = {}

    def const(v):
        if v is None:
            return None
        if v.const_value is not None:
            return v.const_value.numpy()
        prod = v.producer()
        if prod is not None and prod.op_type == "Cast":
            return const(prod.inputs[0])
        if prod is not None and prod.op_type == "Constant":
            return prod.attributes["value"].as_tensor().numpy()
        return None

    def add(arr, kernel):
        a = np.ascontiguousarray(np.asarray(arr).astype(np.int16))
        out[(a.shape, hashlib.sha1(a.tobytes()).hexdigest())] = kernel

    for node in model.graph:
        if node.op_type == "DequantizeLinear":
            w = const(node.inputs[0])
            if w is not None and w.ndim == 2 and np.issubdtype(np.asarray(w).astype(np.int16).dtype, np.integer):
                add(w, "DequantizeLinear")
        elif node.op_type == "MatMulIntegerToFloat":
            w = const(node.inputs[1])
            if w is not None:
                add(w, "MatMulIntegerToFloat")
        elif node.op_type == "MatMulNBits":
            packed = const(node.inputs[1])
            k, n = node.attributes["K"].as_int(), node.attributes["N"].as_int()
            bits = node.attributes["bits"].as_int()
            codes = np.asarray(packed).astype(np.uint8).reshape(n, -1)  # (N, blocks * block [/ 2]); padding past K
            if bits == 4:
                codes = np.stack([codes & 0x0F, codes >> 4], axis=-1).reshape(n, -1)
            q = codes[:, :k].astype(np.int16) - 2 ** (bits - 1)
            add(q.T, "MatMulNBits")
    return out


@functools.lru_cache(maxsize=None)
def _passes_checker(path: str) -> bool:
    try:
        onnx.checker.check_model(path)
        return True
    except Exception:  # noqa: BLE001
        return False


def output_problems(run: CliRun) -> list[str]:
    problems = []
    built = run.built
    if _passes_checker(str(built.model)):  # ORT-optimizer graphs hold ops onnx does not know
        try:
            onnx.checker.check_model(str(run.output))
        except Exception as exc:  # noqa: BLE001
            problems.append(f"onnx checker: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
    feeds, _ = built.eval_inputs()
    ref, source = reference_actions(built)
    try:
        got = _run_model(run.output, feeds, built.variant.fixed_batch)
    except Exception as exc:  # noqa: BLE001
        msg = str(exc).strip().splitlines()
        return problems + [f"output does not run in ORT: {type(exc).__name__}: {msg[-1][:300] if msg else ''}"]
    err = action_error(got, ref, feeds["noise"])
    run.action_error, run.reference = err, source
    if not np.isfinite(err) or err > BOUNDS[run.bits]:
        # diagnostic: is it the graph, or ORT's graph optimizations on it (issue 18's item 11)?
        plain = action_error(_run_model(run.output, feeds, built.variant.fixed_batch,
                                        ort.GraphOptimizationLevel.ORT_DISABLE_ALL), ref, feeds["noise"])
        problems.append(f"action error {err:.4f} vs float ({source}) above the {run.bits} bound {BOUNDS[run.bits]} "
                        f"({plain:.4f} with ORT's graph optimizations off)")
    return problems


def check(run: CliRun, ort_cpu: CliRun | None = None) -> list[str]:
    """Every problem of one case (empty: it passes)."""
    if run.error is not None:
        return [f"exception escaped qvla-compile: {run.last_line()} at {run.last_frame()}"]
    if run.code == 2:
        lines = [l for l in run.stderr.splitlines() if l.strip()]
        return [] if len(lines) == 1 else [f"exit 2 with {len(lines)} stderr lines: {lines[-3:]}"]
    if run.code != 0:
        where = f" [at {run.last_frame()}]" if run.last_frame() else ""
        return [f"exit {run.code}: {run.last_line()}{where}"]
    problems = []
    if run.report is None:
        return ["exit 0 but no report written"]
    problems += role_problems(run)
    census = run.report["census"]
    if census["selected"] == 0:
        problems.append("no linear selected")
    if run.target == "ort-cpu" and census["on_integer_kernel"] != census["selected"]:
        problems.append(f"census incomplete: {census['on_integer_kernel']} of {census['selected']} on an integer kernel")
    if not run.output.exists():
        return problems + ["exit 0 but no output model"]
    problems += output_problems(run)
    if run.target == "qdq" and ort_cpu is not None and ort_cpu.code == 0 and ort_cpu.output.exists():
        mine, theirs = integer_weights(run.output), integer_weights(ort_cpu.output)
        if set(mine) != set(theirs):
            qmax = (run.report["config"].get("weight_qmax"), ort_cpu.report["config"].get("weight_qmax"))
            problems.append(f"integer weights differ from the ort-cpu output's: {len(set(mine) - set(theirs))} of "
                            f"{len(mine)} qdq weights not in ort-cpu's {len(theirs)}"
                            + (f" (weight_qmax qdq {qmax[0]} vs ort-cpu {qmax[1]})" if qmax[0] != qmax[1] else ""))
    return problems


def _log(run: CliRun, problems: list[str]) -> None:
    """With QVLA_CORPUS_LOG=FILE, append one JSON line per case (for a findings table)."""
    path = os.environ.get("QVLA_CORPUS_LOG")
    if not path:
        return
    v = run.built.variant
    row = {"name": v.name, "axes": v.axes(), "ort_optimized": v.ort_optimized, "bits": run.bits, "target": run.target,
           "code": run.code, "seconds": round(run.seconds, 2), "stderr_last": run.last_line(),
           "stderr_lines": len([l for l in run.stderr.splitlines() if l.strip()]), "frame": run.last_frame(),
           "action_error": getattr(run, "action_error", None), "reference": getattr(run, "reference", None),
           "problems": problems, "passed": not problems}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


# ---------------------------------------------------------------------------------------------
# Tests


def test_corpus_covers_every_pair():
    covered, missing, invalid = variants.pair_coverage(VARIANTS)
    assert not missing
    assert len([t for t in covered if len(t) == 2]) == len(variants.valid_pairs())
    assert 40 <= len(VARIANTS) <= 60
    # the cover is deterministic
    assert [v.name for v in variants.corpus()] == [v.name for v in VARIANTS]
    # every pair left out is one no exporter can produce, with its reason
    assert all(reason for reason in invalid.values())


def test_slice_covers_every_axis_value():
    chosen = [BY_NAME[n] for n in SLICE]
    values = {(a, x) for a in variants.AXES for x in variants.AXES[a]}
    covered = {(a, getattr(v, a)) for v in chosen for a in variants.AXES}
    assert covered == values, sorted(values - covered)
    assert {c for cases in SLICE_CASES.values() for c in cases} >= {(b, t) for b in BITS for t in TARGETS}


def _run_case(compiled, name, bits, target):
    run = compiled(name, bits, target)
    ort_cpu = compiled(name, bits, "ort-cpu") if target == "qdq" and run.code == 0 else None
    problems = check(run, ort_cpu)
    _log(run, problems)
    axes = ", ".join(f"{k}={v}" for k, v in BY_NAME[name].axes().items())
    assert not problems, f"{name} ({axes}) {bits} {target}: exit {run.code}\n  " + "\n  ".join(problems)


@pytest.mark.slow
@pytest.mark.parametrize("name,bits,target", _cases(slice_only=False))
def test_corpus_matrix(compiled, name, bits, target):
    """The whole matrix: `pytest -m slow tests/test_variant_corpus.py`."""
    _run_case(compiled, name, bits, target)


@pytest.mark.parametrize("name,bits,target", _cases(slice_only=True))
def test_corpus_slice(compiled, name, bits, target):
    """The default run's representative slice (SLICE x SLICE_CASES)."""
    _run_case(compiled, name, bits, target)
