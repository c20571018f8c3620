"""Stage compile: qvla-compile per config, ORT's quantizers for the baselines (compile/<config>.json)."""

from __future__ import annotations

import os
import time

from bench.baselines import ort_int4_weight_only, ort_kernel_census, ort_quantize_static, weight_accounting
from bench.configs import Config
from bench.context import Bench, rel
from bench.resume import compiler_digest, log, read_json, run_once, sha256, stage_key
from qvla_compiler import cli


def _count(items) -> dict:
    out: dict[str, int] = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return dict(sorted(out.items()))


def report_summary(report: dict) -> dict:
    """The small parts of a qvla compile report the benchmark keeps (the full one stays in --build)."""
    quantized = {}
    for layer in report["layers"]:
        if layer["quantized"]:
            quantized[layer["name"]] = (layer["in_features"], layer["out_features"], layer["role"], layer["region"])
    transforms = report.get("transforms", {})
    return {
        "census": report["census"],
        "roles": report.get("roles"),
        "nodes_before": report.get("nodes_before"),
        "nodes_after": report.get("nodes_after"),
        "report_compile_seconds": report.get("compile_seconds"),
        "quantized_linears": len(quantized),
        "quantized_linears_by_role": _count(f"{v[3]}/{v[2]}" for v in quantized.values()),
        "quantized_fp32_weight_bytes": sum(4 * k * n for k, n, _, _ in quantized.values()),
        "smoothed": sum(bool(t.get("smoothed")) for t in transforms.values()),
        "rotated": sum(bool(t.get("rotated")) for t in transforms.values()),
        "atm": report.get("atm", {}),
        "ohb": report.get("ohb", {}),
        "logit_std": report.get("logit_std", {}),
    }


def compile_command(b: Bench, config: Config) -> list[str]:
    src, out, calib = b.fp32_path(config.steps), b.model_path(config), b.calib_path
    if config.kind == "qvla":
        report_path = b.build / f"{config.name}.report.json"
        return ["qvla-compile", rel(src), "--calib", rel(calib), "-o", rel(out), "--report", rel(report_path),
                *config.args]
    if config.kind == "ort-static":
        return ["python", "bench/baselines.py", "static", rel(src), "--calib", rel(calib), "-o", rel(out)]
    return ["python", "bench/baselines.py", "int4", rel(src), "-o", rel(out)]


def _build(b: Bench, config: Config, command: list[str], payload: dict) -> dict:
    """Run the compile of ``command`` and add its outcome and accounting to ``payload``."""
    src, out, calib = b.fp32_path(config.steps), b.model_path(config), b.calib_path
    report_path = b.build / f"{config.name}.report.json"
    for stale in (out, report_path):
        stale.unlink(missing_ok=True)
    start = time.perf_counter()
    if config.kind == "qvla":
        rc = cli.main(command[1:])
        payload["seconds"] = round(time.perf_counter() - start, 2)
        payload["rc"] = rc
        if report_path.exists():
            payload.update(report_summary(read_json(report_path)))
    else:
        settings = ort_quantize_static(src, calib, out) if config.kind == "ort-static" else ort_int4_weight_only(src, out)
        payload.update(rc=0, seconds=round(time.perf_counter() - start, 2), settings=settings)
    payload["ok"] = payload["rc"] == 0 and out.exists()
    if payload["ok"]:
        payload["output_sha256"] = sha256(out)
        payload["bytes"] = weight_accounting(out)
        payload["bytes"]["fp32_model_bytes"] = weight_accounting(src)["model_bytes"]
        payload["ort_census"] = ort_kernel_census(out)
        if config.kind == "qvla":  # the report's quantized linears must be the file's quantized weights
            payload["bytes"]["matches_report"] = (
                payload["bytes"]["quantized_weights"] == payload["quantized_linears"]
                and payload["bytes"]["quantized_parts_fp32_weight_bytes"] == payload["quantized_fp32_weight_bytes"])
    return payload


def compile_one(b: Bench, config: Config) -> None:
    command = compile_command(b, config)
    inputs = {"model": sha256(b.fp32_path(config.steps)), "compiler": compiler_digest()} | (
        {"calib": sha256(b.calib_path)} if "--calib" in command else {})
    key = stage_key(command, inputs)

    def make() -> dict:
        return _build(b, config, command, {
            "stage": "compile", "config": config.name, "label": config.label, "key": key, "command": command,
            "inputs_sha256": inputs, "revision": b.revision, "load_average": list(os.getloadavg())})

    payload = run_once(b, b.out / "compile" / f"{config.name}.json", key, make, artifacts=[(b.model_path(config), "output_sha256")],
                       message=" ".join(command))
    if payload is not None and not payload["ok"]:
        log(f"compile of {config.name} failed (exit {payload['rc']}); its later stages are skipped")


def run(b: Bench) -> None:
    for config in b.configs:
        if config.kind != "fp32":
            compile_one(b, config)
