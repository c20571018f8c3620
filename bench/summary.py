"""summary.json: every number RESULTS.md, the targets and the plots need, read back from the
(current) stage JSONs under --out. A result whose inputs are not the current export, buffer and
model is left out and listed as stale.

summarize()      the summary (its targets from targets.py)
current_chain()  sha256 of each config's current model, following export -> calib -> compile
"""

from __future__ import annotations

from pathlib import Path

from bench.configs import CONFIGS
from bench.resume import pool_key, read_json
from bench.targets import mt10_targets, targets
from qvla_compiler.runtime.stats import episode_outcomes, paired_outcomes


def _latency_rows(out: Path) -> tuple[dict, dict | None]:
    lat = read_json(out / "latency.json")
    rows = {}
    for r in (lat or {}).get("rows", []):
        rows.setdefault(r["config"], {})[str(r["threads"])] = r
    return rows, lat


def current_chain(out: Path) -> tuple[dict, dict]:
    """sha256 of each config's current model, following export -> calib -> compile; and the exports'.

    A compile result counts only if its inputs are the current export and buffer, so results left
    over from an earlier checkpoint (a resumed run redoes them one by one) never mix into the table.
    """
    exports = {}
    for path in out.glob("export.s*.json"):
        e = read_json(path)
        if e:
            exports[None if path.stem == "export.sdefault" else int(path.stem.split(".s")[1])] = e["model_sha256"]
    calib = (read_json(out / "calib.json") or {}).get("buffer_sha256")
    models = {}
    for name, c in CONFIGS.items():
        src = exports.get(c.steps)
        if c.kind == "fp32":
            models[name] = src
            continue
        comp = read_json(out / "compile" / f"{name}.json")
        if comp and comp.get("ok") and comp["inputs_sha256"].get("model") == src and \
                comp["inputs_sha256"].get("calib", calib) == calib:
            models[name] = comp["output_sha256"]
    return models, exports


def _compile_entry(out: Path, c, models: dict, stale: list) -> dict | None:
    """A config's build: its compile JSON if current (else listed as stale), its export for FP32."""
    comp = read_json(out / "compile" / f"{c.name}.json")
    if c.kind == "fp32":
        exp = read_json(out / f"export.s{c.steps or 'default'}.json")
        return None if exp is None else {"ok": True, "command": exp["command"], "seconds": exp["seconds"],
                                         "bytes": {"model_bytes": exp.get("model_bytes")}}
    if comp is not None and comp.get("ok") and c.name not in models:
        stale.append(f"compile/{c.name}.json")
        return None
    return comp


def _suite_entries(b, c, sha, ref_sha, stale: list) -> dict:
    """A config's suite results made by its current model against its current reference."""
    suites = {}
    for s in b.args.suites:
        v = read_json(b.out / "eval" / c.name / f"{s}.json")
        if v is None:
            continue
        if sha is None or v["inputs_sha256"].get("model") != sha or v["inputs_sha256"].get("reference") != ref_sha:
            stale.append(f"eval/{c.name}/{s}.json")
            continue
        suites[s] = v
    return suites


def _pooled_entry(b, c, suites: dict) -> dict | None:
    """The pooled result, if it pools exactly these suite results."""
    pooled = read_json(b.out / "eval" / c.name / "pooled.json")
    if pooled and (set(pooled.get("suites", [])) != set(suites) or set(suites) != set(b.args.suites) or
                   pooled["key"] != pool_key(b.args.suites, suites)):
        return None
    return pooled


def summarize(b) -> dict:
    """Everything the table, the targets and the plots need, read back from the (current) stage JSONs."""
    out = b.out
    models, exports = current_chain(out)
    lat_rows, lat = _latency_rows(out)
    lat_inputs = (lat or {}).get("inputs_sha256", {})
    configs, stale, outcomes = [], [], {}
    for c in CONFIGS.values():
        comp = _compile_entry(out, c, models, stale)
        sha = models.get(c.name)
        ref = b.reference_of(c)
        ref_sha = None if ref is None else exports.get(None if c.kind == "fp32" else c.steps)
        suites = _suite_entries(b, c, sha, ref_sha, stale)
        pooled = _pooled_entry(b, c, suites)
        latency = lat_rows.get(c.name, {}) if sha is not None and lat_inputs.get(c.name) == sha else {}
        if comp is None and not suites and not latency:
            continue
        outcomes[c.name] = episode_outcomes(r for v in suites.values() for r in v.get("episode_records", []))
        configs.append({
            "name": c.name, "label": c.label, "group": c.group, "kind": c.kind, "steps": c.steps,
            "weight_bits": c.weight_bits, "compile": comp, "latency": latency,
            "suites": {s: {k: v[k] for k in ("successes", "episodes", "success_rate", "ci95", "command", "per_step_error",
                                             "tasks") if k in v} for s, v in suites.items()},
            "pooled": pooled,
        })
    for entry in configs:
        ref = _paired_reference(entry, outcomes)
        if ref is not None and outcomes[entry["name"]]:
            entry["paired"] = {"reference": ref, **paired_outcomes(outcomes[ref], outcomes[entry["name"]])}
        # the quantized rows against the default build too: is a variant better or worse than qv-w4a8?
        if (entry["kind"] != "fp32" and entry["name"] != DEFAULT_ROW and outcomes.get(DEFAULT_ROW)
                and outcomes[entry["name"]] and entry["steps"] == CONFIGS[DEFAULT_ROW].steps):
            entry["paired_default"] = {"reference": DEFAULT_ROW,
                                       **paired_outcomes(outcomes[DEFAULT_ROW], outcomes[entry["name"]])}
    summary = {"benchmark": getattr(b.args, "benchmark", "tabletop"), "suites": b.args.suites, "configs": configs, "calib": read_json(out / "calib.json"),
               "export": read_json(out / "export.sdefault.json"),
               "latency_command": lat["command"] if lat else None,
               "latency_load_average": lat.get("load_average") if lat else None,
               "latency_cpu": lat.get("cpu") if lat else None,
               "scale": read_json(out / "scale.json"), "revision": b.revision, "stale": stale}
    bd = read_json(out / "latency_breakdown.json")
    if bd and all(models.get(n) == sha for n, sha in bd["inputs_sha256"].items() if n != "feed"):
        summary["latency_breakdown"] = bd
    summary["targets"] = mt10_targets(summary) if summary["benchmark"] == "mt10" else targets(summary)
    return summary


DEFAULT_ROW = "qv-w4a8"  # what `qvla-compile` builds by default


def _paired_reference(entry: dict, outcomes: dict) -> str | None:
    """The FP32 row a config's episodes pair with: the FP32 export with the same denoising steps
    (the same seeds and noise), for an FP32 row with other steps the default FP32."""
    if entry["kind"] == "fp32":
        return "fp32" if entry["name"] != "fp32" and "fp32" in outcomes else None
    same_steps = next((n for n, c in CONFIGS.items() if c.kind == "fp32" and c.steps == entry["steps"]), None)
    return same_steps if same_steps in outcomes else None
