"""The role finder and the qvla-compile command line on transformer families the project did not
build (issue 33, item 6): tests/fixtures/families.py exports each from the library users export it
from (transformers, diffusers, torch.nn) with both torch exporters and knows every linear's role.

- test_roles_match_the_family_inventory: every linear the compile finds (qvla_compiler.analyze:
  the compile's normalization passes, then find_layer_roles) has the (role, region) of the
  inventory, identified by its weight (families.weight_keys), every inventoried linear is found,
  and in the action heads each noise-reading linear has one copy per Euler step.
- test_compile_smoke: `qvla-compile G.onnx --calib G.npz -o out.onnx --report r.json` exits 0 and
  the report's census selects exactly the linears the default layout selects given the inventory's
  roles (llm: every q/k/v/o/mlp; action: mlp), each on an integer kernel; a family the compiler
  must refuse (a vision tower alone) exits 2 with one line.

Expectations that fail are real defects of the finder, not expected failures. The TorchScript
exports and the dynamo export of the nn.TransformerDecoder head (the split in_proj weight exists
only there) run by default; the other dynamo exports (5-15 s each) are `slow`. Exports are made once
per session (tmp_path_factory).
"""

from __future__ import annotations

import onnx_ir as ir
import pytest

import families

pytest.importorskip("torch")

# dynamo exports run by default: the packed-weight Split only the dynamo exporter leaves in the graph
DEFAULT_DYNAMO = {"torch-decoder-postnorm"}
# compile smokes run by default (TorchScript): one per kind of model; the others are slow
DEFAULT_COMPILE = {"gpt-neox", "falcon", "t5", "mixtral", "torch-decoder-postnorm", "diffusers-basic-block",
                   "siglip-vision", "mamba"}


def _cases(default) -> list:
    out = []
    for name, family in families.FAMILIES.items():
        for exporter in family.exporters:
            fast = default(name, exporter)
            out.append(pytest.param(name, exporter, id=f"{name}-{exporter}", marks=() if fast else pytest.mark.slow))
    return out


ROLE_CASES = _cases(lambda name, exporter: exporter == "torchscript" or name in DEFAULT_DYNAMO)
COMPILE_CASES = _cases(lambda name, exporter: exporter == "torchscript" and name in DEFAULT_COMPILE)


@pytest.fixture(scope="session")
def family_export(tmp_path_factory):
    """Factory: family_export(name, exporter) -> families.Built (exported once per session)."""
    root = tmp_path_factory.mktemp("families")
    built = {}

    def get(name: str, exporter: str) -> families.Built:
        family = families.FAMILIES[name]
        pytest.importorskip(family.library, minversion=families.MIN_VERSIONS.get(family.library))
        if (name, exporter) not in built:
            built[name, exporter] = families.build(family, exporter, root)
        return built[name, exporter]

    return get


def found_layers(built: families.Built):
    from qvla_compiler import analyze

    return analyze(ir.load(built.model))


@pytest.mark.parametrize("name,exporter", ROLE_CASES)
def test_roles_match_the_family_inventory(family_export, name, exporter):
    built = family_export(name, exporter)
    if built.family.refused == families._REFUSED_NO_BLOCKS:  # no block the roles know: refused, never guessed
        from qvla_compiler.passes.find_layer_roles import LayerRoleError

        with pytest.raises(LayerRoleError, match=built.family.refused):
            found_layers(built)
        return
    layers = found_layers(built)
    problems = families.role_problems(built.family, layers, built.weights)
    table = families.inventory_table(built.family, layers, built.weights)
    assert not problems, (f"{name} ({exporter}): {len(problems)} difference(s) from the inventory:\n  "
                          + "\n  ".join(problems) + "\n\n" + table)


def compile_problems(built: families.Built, run: families.CliRun) -> list[str]:
    """What is wrong with a qvla-compile run on a family export (empty: as expected)."""
    family = built.family
    if family.refused is not None:
        if run.code != 2 or len(run.error_lines) != 1 or family.refused not in run.stderr:
            return [f"expected exit 2 with one line containing {family.refused!r}, got exit {run.code}: "
                    f"{run.stderr.strip()[-2000:]}"]
        return []
    if run.code != 0:
        return [f"exit {run.code}: {run.stderr.strip()[-2000:]}"]
    census = run.report["census"]
    want = families.expected_selected(family, found_layers(built), built.weights)
    problems = []
    if census["selected"] != want:
        problems.append(f"census selected {census['selected']} of {census['linears']} linears, the inventory's roles "
                        f"select {want}")
    gaps = {gap["kind"] for gap in run.report["coverage"]["gaps"]}
    if gaps != family.expected_gaps(built.exporter):
        problems.append(f"coverage gaps {sorted(gaps)}, expected {sorted(family.expected_gaps(built.exporter))}: "
                        + "; ".join(gap["reason"] for gap in run.report["coverage"]["gaps"]))
    if census["on_integer_kernel"] != census["selected"]:
        problems.append(f"{census['selected'] - census['on_integer_kernel']} selected linear(s) not on an integer "
                        "kernel")
    return problems


@pytest.mark.parametrize("name,exporter", COMPILE_CASES)
def test_compile_smoke(family_export, tmp_path, name, exporter):
    built = family_export(name, exporter)
    run = families.run_compile(built.model, built.calib, tmp_path)
    problems = compile_problems(built, run)
    assert not problems, f"qvla-compile {' '.join(run.argv)}:\n  " + "\n  ".join(problems) + f"\n{run.stdout}"
