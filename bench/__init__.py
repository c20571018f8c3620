"""The qvla benchmarks, writing bench/results/ (docs/benchmarks.md).

A package, so its modules import each other as ``bench.*``; run from the repository root:
``python bench/run.py ...`` (README's form: run as a file, it puts the root on sys.path) or
``python -m bench.run ...``, and ``python -m bench.real_graphs ...``.

run.py        the command line: options, then the stages in order
stage_*.py    one module per stage (export, calib, compile, latency, scale, eval, report)
resume.py     the resume rule every stage uses: keys, the done check, the JSON writes
context.py    paths under --build/--out and provenance; configs.py the benchmark's rows
report.py     summary.json and RESULTS.md from the stage JSONs
real_graphs/  LeRobot's policies through qvla-compile (its own command line)

The stages stay flat beside run.py: the folder import graph (tools/import_graph.py) has no
cycles, and a stages/ folder would import bench/ (baselines.py, plots.py) while bench/run.py
imports it. baselines.py, kernels.py, plots.py, reparam_ablation.py, scale.py and
thread_spinning.py import nothing from this package and run as files.
"""
