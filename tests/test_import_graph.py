"""The folder import graph (tools/import_graph.py) has no cycle, and the tool finds the ones it should."""

import importlib.util
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    name = "qvla_tools_import_graph"  # tools/ is not a package; dataclasses need the module registered
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / "import_graph.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(name, None)


def test_project_folder_graph_has_no_cycle(tool):
    graph = tool.build_graph(ROOT)
    assert graph.files > 0 and {"qvla_compiler", "passes", "runtime", "models"} <= graph.nodes
    assert graph.cycles() == [], tool.report(graph)


def test_runtime_does_not_import_models(tool):
    graph = tool.build_graph(ROOT)
    back = {edge: [f"{i.file}:{i.line} {i.name}" for i in imps] for edge, imps in graph.edges.items()
            if edge[0].startswith("runtime") and edge[1] == "models"}
    assert back == {}


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))


def test_tool_maps_installed_names_to_folders_and_finds_cycles(tool, tmp_path):
    _write(tmp_path, {
        "pyproject.toml": """
            [tool.setuptools]
            package-dir = { "qvla_compiler" = "qvla_compiler", "qvla_compiler.runtime" = "runtime", "qvla_compiler.runtime.envs" = "runtime/envs", "qvla_compiler.models" = "models" }
            [tool.pytest.ini_options]
            python_files = ["*_test.py", "test_*.py"]
            """,
        "qvla_compiler/__init__.py": "",
        "runtime/__init__.py": "",
        "runtime/policy.py": """
            def feeds():
                from qvla_compiler.models import CHUNK  # function-local: counted
                return CHUNK
            """,
        "runtime/envs/__init__.py": "from ..policy import feeds\n",  # relative, up one package
        "runtime/policy_test.py": "import qvla_compiler\n",  # a test module: left out by default
        "models/__init__.py": "CHUNK = 8\nfrom qvla_compiler.runtime import envs\n",  # a sub-package
        "bench/__init__.py": "",  # not in package-dir: a package by its __init__.py files
        "bench/stages/__init__.py": "",
        "bench/stages/calib.py": "from ..baselines import feeds\n",
        "bench/run.py": "import baselines\nfrom qvla_compiler.models import CHUNK\n",  # run as a script
        "bench/baselines.py": "from qvla_compiler.runtime.envs import feeds\nfrom qvla_compiler import attr\n"
                              "import qvla_compiler.gone\n",  # a stale name: reported, no edge
    })
    graph = tool.build_graph(tmp_path)
    counts = {edge: len(imps) for edge, imps in graph.edges.items()}
    assert counts == {("runtime", "models"): 1, ("runtime/envs", "runtime"): 1, ("models", "runtime/envs"): 1,
                      ("bench", "models"): 1, ("bench", "runtime/envs"): 1, ("bench", "qvla_compiler"): 1,
                      ("bench/stages", "bench"): 1}
    assert [(i.file, i.line, i.name) for i in graph.unresolved] == [("bench/baselines.py", 3, "qvla_compiler.gone")]
    assert graph.cycles() == [["models", "runtime", "runtime/envs"]]
    assert tool.main(["--root", str(tmp_path)]) == 1
    assert ("runtime", "qvla_compiler") in tool.build_graph(tmp_path, include_tests=True).edges

    (tmp_path / "runtime" / "policy.py").write_text("CHUNK = 8\n")
    assert tool.build_graph(tmp_path).cycles() == []
    assert tool.main(["--root", str(tmp_path)]) == 0
