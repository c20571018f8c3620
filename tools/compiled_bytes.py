"""sha256 of the bundled export compiled under every benchmark configuration, to show a refactor
changed no byte.

    python -m tools.compiled_bytes -o before.json                  # at the old commit, from the root
    python -m tools.compiled_bytes -o after.json --against before.json

Each qvla row of bench/configs.py (4-step export; the 8/16-step rows compile the same graph with
more steps, so they are covered by the 4-step rows' code paths) is compiled with `qvla-compile`
from the export `qvla-export` writes of models/checkpoints/vla.pt, on models/checkpoints/calib.npz,
each as `python -m` of the CLI module in a temporary folder, so PYTHONPATH can point at another
tree's code (the old commit's package laid out as installed). --against exits 1 when any hash differs and names the rows.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from bench.configs import CONFIGS
from qvla_compiler.core.hashing import file_sha256

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--against", type=Path, help="a JSON this tool wrote earlier: exit 1 on any difference")
    ap.add_argument("--only", nargs="*", help="config names (default: every qvla row with the checkpoint's steps)")
    args = ap.parse_args(argv)
    rows = [c for c in CONFIGS.values() if c.kind == "qvla" and c.steps is None and (not args.only or c.name in args.only)]
    hashes = {}
    with tempfile.TemporaryDirectory() as tmp:
        export = Path(tmp) / "vla.onnx"
        subprocess.run([sys.executable, "-m", "qvla_compiler.models.export", "-o", str(export), "--no-check"], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=tmp)
        for c in rows:
            out = Path(tmp) / f"{c.name}.onnx"
            subprocess.run([sys.executable, "-m", "qvla_compiler.cli", str(export), "--calib", str(ROOT / "models/checkpoints/calib.npz"),
                            "-o", str(out), *c.args], check=True, stdout=subprocess.DEVNULL, cwd=tmp)
            hashes[c.name] = file_sha256(out)
            print(f"{c.name:24s} {hashes[c.name][:16]}", flush=True)
    args.output.write_text(json.dumps(hashes, indent=1) + "\n")
    if args.against:
        before = json.loads(args.against.read_text())
        differ = [k for k in hashes if before.get(k) != hashes[k]]
        print(f"{len(hashes) - len(differ)}/{len(hashes)} identical" + (f"; differ: {', '.join(differ)}" if differ else ""))
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
