"""PNG plots of the benchmark, drawn from bench/results/summary.json (see bench/run.py).

success.png    closed-loop success per suite per configuration, bars with 95% Wilson intervals
latency.png    chunk latency as a ratio to FP32 per configuration, 1 and 2 ORT threads
atm_ohb.png    distributions of ATM alpha (per DiT attention head) and OHB beta (per DiT layer)
logit_std.png  attention-logit std per DiT attention layer (mean over heads): teacher, student,
               student after ATM
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib  # optional: matplotlib (the sim extra), only when plots are drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # optional: as above, after the Agg backend is chosen

    return plt


def success(summary: dict, path: Path) -> None:
    plt = _plt()
    rows = [c for c in summary["configs"] if c["suites"]]
    suites = summary["suites"]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(rows) + 2), 4.5))
    width = 0.8 / len(suites)
    x = np.arange(len(rows))
    for i, s in enumerate(suites):
        rate = np.array([c["suites"][s]["success_rate"] if s in c["suites"] else np.nan for c in rows])
        low = np.array([c["suites"][s]["ci95"][0] if s in c["suites"] else np.nan for c in rows])
        high = np.array([c["suites"][s]["ci95"][1] if s in c["suites"] else np.nan for c in rows])
        ax.bar(x + (i - (len(suites) - 1) / 2) * width, 100 * rate, width, label=s,
               yerr=100 * np.nan_to_num(np.stack([rate - low, high - rate])), capsize=2)
    ax.set_xticks(x, [c["name"] for c in rows], rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("success % (95% Wilson CI)")
    ax.set_ylim(0, 105)
    ax.legend(ncol=len(suites), fontsize=8, loc="upper right")
    ax.set_title("closed-loop success per suite")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def latency(summary: dict, path: Path) -> None:
    plt = _plt()
    rows = [c for c in summary["configs"] if c["latency"]]
    threads = sorted({t for c in rows for t in c["latency"]})
    fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(rows) + 2), 4))
    width = 0.8 / max(1, len(threads))
    x = np.arange(len(rows))
    for i, t in enumerate(threads):
        r = [c["latency"].get(t, {}).get("ratio_to_fp32") or np.nan for c in rows]
        ax.bar(x + (i - (len(threads) - 1) / 2) * width, r, width, label=f"{t} thread(s)")
    for y, name in ((0.5, "W4A8 target 0.5x"), (0.35, "W8A8 target 0.35x"), (1.0, "FP32")):
        ax.axhline(y, ls="--", lw=0.8, color="gray")
        ax.text(len(rows) - 0.5, y, name, fontsize=7, va="bottom", ha="right", color="gray")
    ax.set_xticks(x, [c["name"] for c in rows], rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("median chunk latency / FP32")
    ax.legend(fontsize=8)
    ax.set_title("ONNX Runtime CPU chunk latency (interleaved, one process)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _with_report(summary: dict, key: str) -> list[dict]:
    return [c for c in summary["configs"] if (c["compile"] or {}).get(key)]


def atm_ohb(summary: dict, path: Path) -> None:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for c in _with_report(summary, "atm"):
        alphas = np.concatenate([np.asarray(v, float) for v in c["compile"]["atm"].values()])
        a1.hist(alphas, bins=np.linspace(0.75, 1.3, 45), histtype="step", label=f"{c['name']} ({(alphas != 1).sum()}/{alphas.size} != 1)")
    for c in _with_report(summary, "ohb"):
        betas = np.asarray(list(c["compile"]["ohb"].values()), float)
        a2.hist(betas, bins=np.exp(np.linspace(-0.35, 0.35, 36)), histtype="step", label=f"{c['name']} ({(betas != 1).sum()}/{betas.size} != 1)")
    a1.set_title("ATM alpha per DiT attention head")
    a1.set_xlabel("alpha (clip [0.8, 1.25], 1 inside |alpha-1| < 0.05)")
    a2.set_title("OHB beta per DiT attention layer")
    a2.set_xlabel("beta (|log beta| <= 0.3, 1 inside 0.03)")
    for a in (a1, a2):
        a.set_ylabel("count")
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def logit_std(summary: dict, path: Path, configs=("qv-w4a8", "qv-w4a4")) -> None:
    plt = _plt()
    rows = [c for c in _with_report(summary, "logit_std") if c["name"] in configs] or _with_report(summary, "logit_std")[:2]
    fig, axes = plt.subplots(1, max(1, len(rows)), figsize=(6 * max(1, len(rows)), 4), squeeze=False)
    for ax, c in zip(axes[0], rows):
        stats = c["compile"]["logit_std"]
        names = list(stats)
        x = np.arange(len(names))
        for k, style in (("teacher", "o-"), ("student", "s--"), ("student_atm", "^:")):
            ax.plot(x, [np.mean(stats[n][k]) for n in names], style, label=k)
        ax.set_xticks(x, [n.replace("model.dit.", "").replace(".attn.q_proj", "") for n in names], rotation=45,
                      ha="right", fontsize=7)
        ax.set_ylabel("std of attention logits (mean over heads)")
        ax.set_title(f"{c['name']}: DiT attention logit std per layer")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def make_all(summary: dict, out: Path) -> list[Path]:
    out = Path(out)
    made = []
    for name, fn in (("success.png", success), ("latency.png", latency), ("atm_ohb.png", atm_ohb),
                     ("logit_std.png", logit_std)):
        fn(summary, out / name)
        made.append(out / name)
    return made
