"""The import graph points one way: no module imports from a higher layer
(docs/architecture.md "Layers"), at the top of a file or inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# where each package of the distribution lives in the source tree
PACKAGES = {"flair_rec": ROOT / "flair_rec", "flair_rec.cli": ROOT / "cli",
            "flair_rec.envs": ROOT / "envs", "flair_rec.pipelines": ROOT / "pipelines",
            "flair_rec.serving": ROOT / "serving"}
LAYERS = {
    0: ["errors", "utils", "threads", "progress", "profiling", "folder_swap"],
    1: ["spec", "registry", "config", "candidates", "propensity", "catalog", "logs",
        "item_keys", "envs", "diagnostics"],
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


def _imports(path: Path, module: str):
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    typing_only = {id(inner) for node in ast.walk(tree) if isinstance(node, ast.If)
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
