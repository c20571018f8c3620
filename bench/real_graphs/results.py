"""bench/results/real_graphs.json (merged per policy, size and graph) and its Markdown table."""

from __future__ import annotations

import json
import sys
from importlib.metadata import version
from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "results"


def versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for dist in ("torch", "onnx", "onnxruntime", "onnxscript", "onnx-ir", "transformers", "lerobot"):
        try:
            out[dist] = version(dist)
        except Exception:
            out[dist] = None
    return out


def save_results(update: dict, path: Path = RESULTS / "real_graphs.json") -> dict:
    """Merge `update` ({policy: {scale: {graph: entry}}}) into the results file; rewrite the table."""
    data = json.loads(path.read_text()) if path.exists() else {}
    data["environment"] = versions()
    policies = data.setdefault("policies", {})
    for name, scales in update.items():
        for scale, graphs in scales.items():
            policies.setdefault(name, {}).setdefault(scale, {}).update(graphs)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)
    markdown = path.with_suffix(".md")
    tmp = markdown.with_suffix(".md.tmp")
    tmp.write_text(results_table(data))
    tmp.replace(markdown)
    return data


# Causes recognized in a result, so the report says why a graph is not handled (each test reads the
# recorded data; none is asserted by hand).
def results_table(data: dict) -> str:
    env = data.get("environment", {})
    lines = ["# Real VLA graphs through qvla-compile", "",
             "Written by `python -m bench.real_graphs` (method in bench/real_graphs/__init__.py); do not edit by hand. LeRobot "
             f"{env.get('lerobot')}, transformers {env.get('transformers')}, torch {env.get('torch')}, onnxruntime "
             f"{env.get('onnxruntime')}. Random weights, built offline.", "",
             "- `reduced`: 2 LLM and 2 expert layers (GR00T: select_layer 2, 2 DiT blocks), 1 vision layer, vocabulary "
             "1024, 2 Euler steps; widths, heads, KV heads and head dims at the default.",
             "- `full`: the denoise graph with the action expert at its default depth and size (pi0/pi0.5: Gemma 300M, "
             "18 layers; SmolVLA: 16 layers, 720 wide); the backbone enters as its K/V, so its depth does not change "
             "the graph.",
             "- `check`: every LLM linear and action-expert MLP quantized on an integer kernel, every action q/k/v/o "
             "float, nothing else quantized (the issue's checks). `roles exact`: every linear's role and region equal "
             "the module inventory's (module path from `pkg.torch.onnx.name_scopes`).",
             "- `rel err`: relative L2 of the compiled graph's output vs the float graph's on 4 held-out random "
             "inputs; `on calib`: on the 8 calibration samples. `peak MB`: the compiler process's VmHWM.", "",
             "| policy | size | graph | linears (llm / action mlp / action attn) | bits | check | rel err | on calib "
             "| compile s | peak MB | onnx MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    notes: dict[tuple, list[str]] = {}  # (graph, lines) -> the bits they hold for
    roles = []
    for name, scales in data.get("policies", {}).items():
        for scale, graphs in scales.items():
            for graph, entry in graphs.items():
                where = f"{name} {scale} {graph}"
                if "compiles" not in entry:
                    lines.append(f"| {name} | {scale} | {graph} | - | - | not run | | | | | |")
                    notes.setdefault((where, (entry.get("error", "unknown error"),)), [])
                    continue
                size = f"{entry['onnx_bytes'] / 2**20:.0f}" + (" (external data)" if entry["export"]["external_data"] else "")
                for b, c in entry["compiles"].items():
                    if "check" not in c:
                        lines.append(f"| {name} | {scale} | {graph} | - | {b} | compile failed (exit {c['returncode']}) "
                                     f"| | | {c['seconds']} | {c['peak_rss_mb']} | {size} |")
                        text = (f"exit {c['returncode']}: `{(c.get('error') or ['?'])[-1]}`",)
                        notes.setdefault((where, text), []).append(b)
                        continue
                    chk, inv = c["check"], c["check"]["inventory"]
                    status = "pass" if chk["passed"] else f"FAIL ({len(chk['failures'])} linears)"
                    status += "; roles exact" if chk["roles_match"] else f"; {len(chk['role_mismatches'])} roles differ"
                    if c["via"] != "qvla-compile":
                        status += f"; default CLI failed, compiled with `{c['via']}`"
                    lines.append(f"| {name} | {scale} | {graph} | {inv['llm_linears']} / {inv['action_mlp']} / "
                                 f"{inv['action_attn']} | {b} | {status} | {c['vs_float']['rel_l2']:.3g} | "
                                 f"{c['vs_float_on_calib']['rel_l2']:.3g} | {c['seconds']} | {c['peak_rss_mb']} | {size} |")
                    if b == next(iter(entry["compiles"])):
                        roles.append(f"| {name} | {scale} | {graph} | {entry['model']['parameters'] / 1e6:.0f}M | "
                                     f"{entry['export']['export_seconds']} | {entry['export']['vs_eager']['rel_l2']:.1e} | "
                                     + ", ".join(f"{k} {v}" for k, v in c["roles"].items()) + " |")
                    if not chk["passed"] or not chk["roles_match"]:
                        summary = {}
                        for m in chk["role_mismatches"]:
                            key = f"{m['module'].split('.layers.')[0].rsplit('.', 1)[-1]} {m['module'].rsplit('.', 1)[-1]}: " \
                                  f"expected {m['expected']}, found {m['found']}"
                            summary[key] = summary.get(key, 0) + 1
                        text = (f"{len(chk['failures'])} check failures, {len(chk['role_mismatches'])} role mismatches"
                                + (f" ({'; '.join(f'{k} x{v}' for k, v in summary.items())})" if summary else ""),
                                *(f"failing: {f}" for f in chk["failures"][:6]))
                        notes.setdefault((where, text), []).append(b)
    lines += ["", "## Roles found (first bits of each graph)", "",
              "| policy | size | graph | built model params | export s | export vs eager | region/role counts |",
              "|---|---|---|---|---|---|---|", *roles]
    lines += ["", "## Not handled, and why", ""]
    for (where, text), bits in notes.items():
        lines.append(f"- **{where}{' ' + ', '.join(bits) if bits else ''}**: {text[0]}")
        lines += [f"  - {t}" for t in text[1:]]
    if not notes:
        lines.append("Every graph passes every check.")
    return "\n".join(lines) + "\n"

