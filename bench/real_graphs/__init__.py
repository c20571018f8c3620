"""Compile real VLA graphs: LeRobot's pi0, pi0.5, SmolVLA and GR00T, built offline with random weights.

For each policy this script
1. builds the LeRobot model from config objects only (no hub, no tokenizer: token ids are fed
   directly), at a reduced depth and small vocabulary, or with the action expert at its default
   size (`--full`, denoise graph only);
2. exports two graphs with the dynamo exporter: the one-step denoise graph (the action head given
   the backbone's prefix K/V or features as inputs) and the full sampling loop (all Euler steps
   unrolled) and checks each against eager PyTorch in ONNX Runtime. The batch axis is dynamic;
   where torch.export specializes it (model code looping over the batch) the graph is exported at
   batch 1, as a deployment would have it, and weights go to external data past 2 GB;
3. runs `qvla-compile --explain`, then compiles at w8a8 and w4a8 with the default layout
   (llm+dit-mlp) on a calibration buffer of random inputs;
4. checks the compile report against the module inventory: each linear's module path is read
   from the node's `pkg.torch.onnx.name_scopes` (ground truth, never used by the compiler's role
   finding) and mapped to the role/region the module has in the policy. Every LLM linear and every
   action-expert MLP linear must be quantized and on an integer kernel; every action-expert
   q/k/v/o must stay float;
5. runs the compiled graph in ONNX Runtime and records the output error against the float graph
   on random inputs, the compile time and the compiler's peak memory (max RSS of the
   `qvla-compile` process).

Results: bench/results/real_graphs.json and bench/results/real_graphs.md.

    nice -n 19 python -m bench.real_graphs --policy pi0 [--full] [--graph denoise|loop|both]

(from the repo root). Modules: offline_stubs (the
torchvision stub, offline hub: the package's qvla_compiler/runtime/lerobot_env.py), common (sizes, shared build helpers), pi / smolvla / groot (each policy's
builder, graph wrappers and random inputs; SmolVLA's graph modules are the package's,
qvla_compiler/models/lerobot_graphs.py, which `qvla-export --lerobot` exports from a saved folder),
inventory (the module-path ground truth and the report check), measure (qvla-compile in a
subprocess, ORT runs), policies (the table of the four), results (the JSON and its Markdown table),
runner (one graph end to end, and the command line; the dynamo export is the package's,
qvla_compiler/models/dynamo_export.py).

Install (the policies' extra dependencies; never part of the default install):
    pip install -r bench/requirements-real-graphs.txt && pip install --no-deps lerobot==0.4.4

Two pieces of LeRobot's environment cannot be installed here and are supplied by this package:
- pi0/pi0.5 need transformers patched by openpi's `transformers_replace` (a git branch, not on
  PyPI): adaptive RMSNorm with a conditioning Linear (scale, shift, gate), gated residuals, and
  attention that concatenates a prefix K/V cache without updating it. The package's
  `qvla_compiler.models.openpi_gemma.install_openpi_gemma` (also what `qvla-export --lerobot`
  uses) adds exactly these to transformers' Gemma classes while a pi model is built.
- lerobot imports torchvision at module level (datasets, transforms), but the only torchvision
  wheels reachable are CUDA builds that do not load against the CPU torch. None of the four
  policies calls torchvision on these paths, so an import stub stands in for it; any call into
  it raises, except transforms.ToTensor (reading a LeRobotDataset's PNG frames; lerobot_env.py).
"""
