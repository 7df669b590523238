"""The checks that keep the tree a product: no import cycles, a ROS-free core, docs/ and
models/ within their limits, no history in the code, the node's dependencies declared as
package.xml says, a licence and a lint that passes."""
from __future__ import annotations

import ast
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[3]
PACKAGE = REPO_ROOT / "dbicp_ros"
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".svg", ".gif"}
DOCS_MAX_BYTES = 2 * 1024 * 1024
CARD_MAX_LINES = 200
METADATA_MAX_BYTES = 20 * 1024
CARD_SECTIONS = ("Intended use", "Inputs and ICP settings", "Training data and licence", "Evaluation",
                 "Limits", "Speed", "How to reproduce")
MODULE_DOCSTRING_MAX_LINES = 12
# What the code must not carry: issue numbers, results paths, dates, benchmark rounds.
HISTORY = re.compile(r"\bissues? ?#?\d+|docs/results|\b20\d\d-\d\d-\d\d\b|"
                     r"\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth) round\b", re.IGNORECASE)


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO_ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def package_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imported_modules(path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that `path` imports, anywhere in the file (a function-level
    import is a dependency too): `from a.b import c` names a.b.c when that is a module,
    else a.b."""
    here = module_name(path)
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = here.split(".") if is_package else here.split(".")[:-1]
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{alias.name}" for alias in node.names] + [base]
        else:
            continue
        for target in targets:
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != here and target.startswith("dbicp_ros"):
                found.add(target)
                break
    return found


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one node."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in graph.get(node, ()):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


@pytest.fixture(scope="module")
def import_graph() -> dict[str, set[str]]:
    modules = package_modules()
    return {name: imported_modules(path, modules) for name, path in modules.items()}


def test_the_checker_finds_a_cycle():
    assert strongly_connected({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert strongly_connected({"a": {"b"}, "b": set()}) == []


def test_no_module_imports_itself_back(import_graph):
    assert strongly_connected(import_graph) == []


def test_no_subpackage_imports_itself_back(import_graph):
    """Subpackages and top-level modules as nodes; a package's __init__ re-exporting its own
    modules is not a dependency between packages."""
    def unit(module: str) -> str:
        return ".".join(module.split(".")[:2])

    graph: dict[str, set[str]] = {}
    for module, targets in import_graph.items():
        for target in targets:
            if unit(module) != unit(target):
                graph.setdefault(unit(module), set()).add(unit(target))
    assert strongly_connected(graph) == []


def test_only_the_ros_edge_imports_rclpy():
    """rclpy only in dbicp_ros/ros/; the core never reaches into dbicp_ros.ros either, only
    the tools that write the node's messages (replay's odometry.mcap) and the command line."""
    tools = (PACKAGE / "replay", PACKAGE / "commands")
    rclpy_users, ros_users = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        if (PACKAGE / "ros") in path.parents:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            if any(n.split(".")[0] == "rclpy" for n in names):
                rclpy_users.append(str(path.relative_to(REPO_ROOT)))
            if any(n.startswith("dbicp_ros.ros") for n in names) and not any(t in path.parents for t in tools):
                ros_users.append(str(path.relative_to(REPO_ROOT)))
    assert rclpy_users == [] and ros_users == []


def test_docs_hold_only_markdown_and_images_within_the_limit():
    files = [p for p in (REPO_ROOT / "docs").rglob("*") if p.is_file()]
    odd = [str(p.relative_to(REPO_ROOT)) for p in files if p.suffix.lower() not in {".md", *IMAGE_SUFFIXES}]
    assert odd == []
    assert sum(p.stat().st_size for p in files) <= DOCS_MAX_BYTES


def test_models_ship_at_most_two_each_with_card_and_small_metadata():
    models = sorted((REPO_ROOT / "models").glob("*.pt"))
    assert 1 <= len(models) <= 2
    manifest = json.loads((REPO_ROOT / "models" / "manifest.json").read_text())
    assert sorted(manifest["models"]) == [m.name for m in models]
    for model in models:
        metadata = model.with_suffix(".json")
        assert metadata.stat().st_size <= METADATA_MAX_BYTES, metadata.name
        card = model.with_suffix(".md").read_text().splitlines()
        assert len(card) <= CARD_MAX_LINES, model.name
        headings = [line.lstrip("#").strip() for line in card if line.startswith("## ")]
        positions = [next((i for i, h in enumerate(headings) if h.startswith(s)), None) for s in CARD_SECTIONS]
        assert None not in positions and positions == sorted(positions), (model.name, headings)


def test_the_code_speaks_of_the_product_not_its_history():
    offenders = [f"{p.relative_to(REPO_ROOT)}:{n}: {line.strip()}" for p in sorted(PACKAGE.rglob("*.py"))
                 for n, line in enumerate(p.read_text().splitlines(), 1) if HISTORY.search(line)]
    assert offenders == []


def test_the_history_pattern_catches_what_it_should():
    for line in ("see issue 10", "(docs/results/v2/x.md)", "on 2026-12-24", "the sixth round"):
        assert HISTORY.search(line), line
    assert not HISTORY.search("the tissue of 10 scans")


def test_module_docstrings_are_short():
    long = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        docstring = ast.get_docstring(ast.parse(path.read_text()), clean=False) or ""
        if len(docstring.strip().splitlines()) > MODULE_DOCSTRING_MAX_LINES:
            long[str(path.relative_to(REPO_ROOT))] = len(docstring.strip().splitlines())
    assert long == {}


def test_licence_and_changelog():
    licence = (REPO_ROOT / "LICENSE").read_text()
    assert "Apache License" in licence and "Version 2.0" in licence
    assert 'license="Apache-2.0"' in (REPO_ROOT / "setup.py").read_text()
    assert "<license>Apache-2.0</license>" in (REPO_ROOT / "package.xml").read_text()
    assert (REPO_ROOT / "CHANGELOG.md").read_text().startswith("# Changelog")


def test_the_node_imports_only_what_package_xml_declares():
    """Importing the node and everything it loads for a model pulls in no tool-only library,
    and every python3-* dependency of package.xml is one the node really imports."""
    declared = set(re.findall(r"<exec_depend>python3-([\w-]+)</exec_depend>",
                              (REPO_ROOT / "package.xml").read_text()))
    import_names = {"yaml": "yaml", "numpy": "numpy", "scipy": "scipy", "pykdtree": "pykdtree",
                    "threadpoolctl": "threadpoolctl", "torch": "torch"}
    code = ("import sys, json\n"
            "import dbicp_ros.ros.node, dbicp_ros.covariance.learned, dbicp_ros.covariance.model_server\n"
            "import dbicp_ros.model.loader\n"
            "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    def top_level_modules(source: str) -> set[str]:
        return set(json.loads(subprocess.run([sys.executable, "-c", source], check=True, capture_output=True,
                                             text=True, cwd=REPO_ROOT).stdout))

    loaded = top_level_modules(code)
    # What torch itself pulls in (some builds import tqdm) is torch's, not ours.
    by_torch = top_level_modules("import sys, json, torch\nprint(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    tool_only = {"open3d", "matplotlib", "tqdm", "evo", "rosbags", "gtsam", "pytransform3d", "hypothesis"}
    assert (loaded - by_torch) & tool_only == set()
    assert declared == set(import_names)
    assert {import_names[d] for d in declared} <= loaded


def test_lint_passes():
    result = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", "dbicp_ros"],
                            capture_output=True, text=True, cwd=REPO_ROOT)
    assert result.returncode == 0, result.stdout[-3000:]
