"""The import graph points one way: no module imports from a higher layer
(docs/architecture.md "Layers"), at the top of a file or inside a function. And other facts
of the source tree's layout: every package ships in the wheel, the list of modules that
import torch is true, no file or function outside tests/ is overlong."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# where each package of the distribution lives in the source tree
PACKAGES = {"flair_rec": ROOT / "flair_rec", "flair_rec.cli": ROOT / "cli",
            "flair_rec.envs": ROOT / "envs", "flair_rec.pipelines": ROOT / "pipelines",
            "flair_rec.serving": ROOT / "serving"}
LAYERS = {
    0: ["errors", "utils", "threads", "progress", "profiling", "folder_swap", "toml_io"],
    1: ["spec", "registry", "config", "preset_files", "candidates", "propensity", "catalog",
        "logs", "item_keys", "id_map", "envs", "diagnostics"],
    2: ["agents", "networks", "replay", "checkpoints"],
    3: ["training", "offline", "export", "bundle_update", "evaluation", "serving", "feedback",
        "obp_export", "obp_import", "picture"],
    4: ["cli", "pipelines"],
}
LAYER_OF = {name: layer for layer, names in LAYERS.items() for name in names}


def _modules():
    for package, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            name = ".".join([package, *parts]).removesuffix(".__init__")
            yield name, path


def _part(module: str) -> str | None:
    """``flair_rec.agents.flair`` -> ``agents``; None outside the package or at its root."""
    parts = module.split(".")
    return parts[1] if parts[0] == "flair_rec" and len(parts) > 1 else None


def _imports(path: Path, module: str, *, typing: bool = False):
    """The modules ``module`` imports (at the top or in a function); with ``typing``, also
    those imported for annotations only (under ``if TYPE_CHECKING``)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    typing_only = set() if typing else {
        id(inner) for node in ast.walk(tree) if isinstance(node, ast.If)
        and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"
        for inner in ast.walk(node)}  # annotations only: not an import at run time
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base]) if base else ".".join(anchor)
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)


def test_every_part_of_the_package_has_a_layer():
    parts = {_part(name) for name, _ in _modules()} - {None}
    assert parts - set(LAYER_OF) == set()


def test_no_import_points_up():
    upward = []
    for module, path in _modules():
        here = _part(module)
        if here is None:
            continue
        for target in _imports(path, module):
            there = _part(target)
            if there in LAYER_OF and LAYER_OF[there] > LAYER_OF[here]:
                upward.append(f"{module} -> {target}")
    assert upward == []


KNOWN_CIRCLES: list[list[str]] = []  # none: a new circle fails the test


def _circles() -> list[list[str]]:
    """The module groups that import each other, round and round (strongly connected
    components of the import graph, annotation-only imports included), sorted."""
    paths = dict(_modules())
    graph = {}
    for module, path in paths.items():
        targets = set()
        for target in _imports(path, module, typing=True):
            while target and target not in paths:  # ``a.b.name`` -> the module ``a.b``
                target = target.rpartition(".")[0]
            if target and target != module:
                targets.add(target)
        graph[module] = sorted(targets)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles = []

    def visit(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in graph[node]:
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            group = []
            while not group or group[-1] != node:
                group.append(stack.pop())
            if len(group) > 1:
                circles.append(sorted(group))

    for node in graph:
        if node not in index:
            visit(node)
    return sorted(circles)


def test_no_module_imports_itself_round_a_circle():
    assert [c for c in _circles() if c not in KNOWN_CIRCLES] == []


def test_every_package_ships_in_the_wheel():
    """pyproject lists the packages explicitly: a new sub-package must be added there."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    found = {name for name, path in _modules() if path.name == "__init__.py"}
    assert found - listed == set()


def _torch_modules() -> list[str]:
    """The list of docs/architecture.md "Ground rules": the modules that import torch."""
    import re

    text = (ROOT / "docs" / "architecture.md").read_text()
    found = re.search(r"checks this list both ways\):(.*?)`\.", text, re.DOTALL)
    assert found, "docs/architecture.md lost its list of the modules that import torch"
    return re.findall(r"`(flair_rec[\w.]*)`", found.group(1) + "`")


def _covered(module: str, listed: list[str]) -> bool:
    return any(module == name or module.startswith(f"{name}.") for name in listed)


def test_the_listed_modules_are_the_ones_that_import_torch():
    """Every module the list names imports torch (each in a fresh interpreter); all the
    others, imported together in one, do not."""
    import subprocess
    import sys

    listed = _torch_modules()
    names = {name for name, _ in _modules()}
    assert set(listed) <= names
    probe = ("import importlib, sys\nfor name in sys.argv[1:]:\n"
             "    importlib.import_module(name)\n"
             "    if 'torch' in sys.modules:\n        sys.exit(f'{name} imports torch')\n")
    free = sorted(name for name in names if not _covered(name, listed))
    done = subprocess.run([sys.executable, "-c", probe, *free], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    check = ("import importlib, sys\nimportlib.import_module(sys.argv[1])\n"
             "assert 'torch' in sys.modules\n")
    runs = {name: subprocess.Popen([sys.executable, "-c", check, name], text=True,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            for name in listed}  # side by side: each pays for importing torch
    for name, run in runs.items():
        _, err = run.communicate(timeout=300)
        assert run.returncode == 0, f"{name} does not import torch: {err[-500:]}"


MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80


def _source_files() -> list[Path]:
    """The Python files outside tests/: the package's folders, scripts/ and benchmarks/."""
    folders = [*PACKAGES.values(), ROOT / "scripts", ROOT / "benchmarks"]
    return sorted(path for folder in folders for path in folder.rglob("*.py"))


def test_no_file_or_function_outside_the_tests_is_too_long():
    """Files of at most 600 lines, functions (their decorators not counted) of at most 80."""
    too_long = []
    for path in _source_files():
        text = path.read_text()
        where = path.relative_to(ROOT)
        if len(text.splitlines()) > MAX_FILE_LINES:
            too_long.append(f"{where}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    too_long.append(f"{where}:{node.lineno} {node.name}: {lines} lines")
    assert too_long == []
