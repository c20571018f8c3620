"""PNG figures of a compile report: ATM alpha per head, OHB beta per layer, logit std per layer.

The last one is the paper's figure: the spread of each DiT attention's logits for the teacher, the
quantized student before ATM and after ATM (mean over heads).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_plots(report: dict, folder: str | Path) -> list[Path]:
    import matplotlib  # late: pyplot's import costs ~1 s, paid only when --plot is given

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # late: as above

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name):
        path = folder / name
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    atm = report.get("atm") or {}
    if atm:
        alphas = np.array([v for v in atm.values()], dtype=float)
        fig, ax = plt.subplots(figsize=(6, 3.2))
        im = ax.imshow(alphas, aspect="auto", cmap="coolwarm", vmin=0.8, vmax=1.25)
        ax.set_xlabel("head"), ax.set_ylabel("DiT attention layer"), ax.set_title("ATM alpha per head")
        ax.set_yticks(range(len(atm)), [_short(n) for n in atm], fontsize=6)
        fig.colorbar(im, ax=ax)
        save(fig, "atm_alpha.png")
    ohb = report.get("ohb") or {}
    if ohb:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        ax.bar(range(len(ohb)), list(ohb.values()), color="tab:green")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xticks(range(len(ohb)), [_short(n) for n in ohb], rotation=60, fontsize=6)
        ax.set_ylabel("beta"), ax.set_title("OHB beta per layer")
        save(fig, "ohb_beta.png")
    stds = report.get("logit_std") or {}
    if stds:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        x = np.arange(len(stds))
        for key, label, style in (("teacher", "teacher (float)", "o-"), ("student", "student", "s--"),
                                  ("student_atm", "student + ATM", "^:")):
            ax.plot(x, [np.mean(v[key]) for v in stds.values()], style, label=label)
        ax.set_xticks(x, [_short(n) for n in stds], rotation=60, fontsize=6)
        ax.set_ylabel("std of attention logits"), ax.legend(fontsize=7)
        ax.set_title("Attention logit spread per DiT layer")
        save(fig, "logit_std.png")
    return written


def _short(name: str) -> str:
    parts = name.split(".")
    return ".".join(parts[-4:]) if len(parts) > 4 else name
