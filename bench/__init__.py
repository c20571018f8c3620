"""The qvla benchmarks, writing bench/results/ (docs/benchmarks.md).

A package, so its modules import each other as ``bench.*``; run from the repository root as
modules: ``python -m bench.run ...``, ``python -m bench.scale``, ``python -m bench.real_graphs ...``
(the same for handoff, openvino_peer, nncf_baseline, real_latency, fuse_latency, open_loop).
The scripts that import nothing from this package also run as files (``python bench/memory.py``:
baselines.py, kernels.py, memory.py, mujoco_versions.py, reparam_ablation.py, thread_spinning.py,
fp16_kernel_casts.py).

run.py        the command line: options, then the stages in order (the benchmarks themselves:
              qvla-reproduce's registry, models/reproduce.py BENCHMARKS)
stage_*.py    one module per stage (export, calib, compile, latency, scale, eval, report)
resume.py     the resume rule every stage uses: keys, the done check, the JSON writes
context.py    paths under --build/--out and provenance; configs.py the benchmark's rows
summary.py    summary.json from the stage JSONs; targets.py the targets; report.py RESULTS.md
scale.py      the compiler on a >= 100M-parameter random VLA; scale_sweep.py its --sweep
block_graphs.py  the hand-built linear and attention blocks (handoff.py, tests/test_handoff.py)
real_graphs/  LeRobot's policies through qvla-compile (its own command line)

The stages stay flat beside run.py: the folder import graph (tools/import_graph.py) has no
cycles, and a stages/ folder would import bench/ (baselines.py, plots.py) while bench/run.py
imports it.
"""
