"""The agent registry by name, torch-free: config checks, the CLI, the experiment grids and
the tests read the agents here without importing torch.

A new agent is one new file under ``flair_rec/agents/`` plus one line in ``AGENT_CLASSES``
(docs/architecture.md "Adding an agent"). What the agent is -- the env kinds it runs on,
whether it exports, the ``AgentConfig`` options it reads -- it declares itself, as class
attributes next to its code (``flair_rec.agents.base.AgentBase``); :func:`agent_info`
reads them from the agent's source file with ``ast``, so neither the agent nor torch is
imported. The declarations may name the option groups of ``flair_rec.spec``
(``*EPSILON_OPTIONS``) and a base class's declaration (``*FlairAgent.OPTIONS``); an
attribute a class does not set is its base class's.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import importlib
import importlib.util
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flair_rec.errors import ConfigError
from flair_rec.spec import SHARED_OPTIONS, AgentConfig

# name -> "module:Class" (imported on first use by agent_class)
AGENT_CLASSES: dict[str, str] = {
    "flair": "flair_rec.agents.flair:FlairAgent",
    "dqn-oracle": "flair_rec.agents.dqn_oracle:DQNOracleAgent",
    "ddpg-knn": "flair_rec.agents.ddpg_knn:DDPGKnnAgent",
    "ddpg2-knn": "flair_rec.agents.ddpg2_knn:DDPG2KnnAgent",
    "savo": "flair_rec.agents.savo:SavoAgent",
    "sac-knn": "flair_rec.agents.sac_knn:SacKnnAgent",
    "joint": "flair_rec.agents.joint:JointAgent",
    "flair-no-cascade": "flair_rec.agents.flair_no_cascade:FlairNoCascadeAgent",
    "flair-diversity": "flair_rec.agents.flair_diversity:FlairDiversityAgent",
    "ddpg": "flair_rec.agents.ddpg:DDPGAgent",
    "td3": "flair_rec.agents.td3:TD3Agent",
    "cem": "flair_rec.agents.cem:CEMAgent",
}
AGENT_NAMES: tuple[str, ...] = tuple(AGENT_CLASSES)
"""The agents of the package (``agent_names()`` also holds those registered at run time)."""

_FIELDS = frozenset(f.name for f in dataclasses.fields(AgentConfig))
ENV_KINDS = ("discrete", "continuous")
"""An item catalog (RecSim, MineWorld) / an action box (Reacher)."""


@dataclass(frozen=True)
class AgentInfo:
    """What an agent declares about itself (``flair_rec.agents.base.AgentBase``)."""

    name: str
    target: str
    """``"module:Class"``."""
    envs: tuple[str, ...]
    """The env kinds it runs on (``ENV_KINDS``)."""
    exports: bool
    """Whether ``flair-rec export`` writes its runs as bundles (it has a retrieval actor)."""
    options: tuple[str, ...]
    """Its agent-specific ``AgentConfig`` fields (every agent reads ``SHARED_OPTIONS``)."""
    offline_options: tuple[str, ...]
    """Fields it reads when training from a decision log; empty: it does not."""
    description: str
    """The first sentence of its class docstring."""

    @property
    def trains_from_logs(self) -> bool:
        return bool(self.offline_options)


def agent_names() -> tuple[str, ...]:
    """Every registered agent, the package's first."""
    return tuple(AGENT_CLASSES)


def register_agent(name: str, target: str) -> None:
    """Register ``target`` (``"module:Class"``) as agent ``name`` (a plug-in, a test's toy
    agent); the package's own agents are the lines of ``AGENT_CLASSES``."""
    AGENT_CLASSES[name] = target
    agent_info.cache_clear()


def check_agent_name(name: str) -> str:
    """``name`` if it is a registered agent, else ConfigError with the nearest registered
    name (when one is close) and the valid ones."""
    if name not in AGENT_CLASSES:
        names = agent_names()
        close = difflib.get_close_matches(str(name), names, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else ";"
        raise ConfigError(f"unknown agent {name!r}{hint} valid: {', '.join(names)}")
    return name


def agent_class(name: str) -> type:
    """The agent class registered as ``name`` (imports its module, and so torch)."""
    module, _, cls = AGENT_CLASSES[check_agent_name(name)].partition(":")
    return getattr(importlib.import_module(module), cls)


@functools.cache
def agent_info(name: str) -> AgentInfo:
    """The declarations of agent ``name``, read from its source (torch-free)."""
    target = AGENT_CLASSES[check_agent_name(name)]
    module, _, cls = target.partition(":")
    read = functools.partial(_class_attribute, module, cls)
    info = AgentInfo(name=name, target=target, envs=tuple(read("ENVS")),
                     exports=bool(read("EXPORTS")), options=tuple(read("OPTIONS")),
                     offline_options=tuple(read("OFFLINE_OPTIONS")),
                     description=first_sentence(ast.get_docstring(_source(module).classes[cls])
                                                or ""))
    fields = {f.name for f in dataclasses.fields(AgentConfig)}
    wrong = sorted(set(info.options + info.offline_options) - fields) or sorted(
        set(info.envs) - set(ENV_KINDS))
    if wrong:
        raise ConfigError(f"agent {name} ({target}) declares {wrong[0]!r}, which is no "
                          f"AgentConfig field / env kind")
    return info


def agent_description(name: str) -> str:
    """The first sentence of the agent class's docstring (torch-free)."""
    return agent_info(name).description


def offline_agents() -> tuple[str, ...]:
    """The agents ``flair-rec train --logs`` trains (they declare ``OFFLINE_OPTIONS``)."""
    return tuple(name for name in agent_names() if agent_info(name).trains_from_logs)


def option_agents(field: str) -> tuple[str, ...] | None:
    """The agents the AgentConfig field ``field`` applies to; None: shared by every agent
    (or no field: the config's key check names it)."""
    if field in SHARED_OPTIONS or field not in _FIELDS:
        return None
    return tuple(name for name in agent_names()
                 if field in agent_info(name).options + agent_info(name).offline_options)


def option_applies(field: str, agent: str) -> bool:
    """Whether the AgentConfig field ``field`` is an option of ``agent``."""
    agents = option_agents(field)
    return agents is None or agent in agents


def agent_options(agent: str) -> tuple[str, ...]:
    """The AgentConfig fields that apply to ``agent`` (shared and its own), in field order."""
    info = agent_info(agent)
    own = set(info.options) | set(info.offline_options)
    return tuple(f.name for f in dataclasses.fields(AgentConfig)
                 if f.name in SHARED_OPTIONS or f.name in own)


def first_sentence(text: str) -> str:
    """The first sentence of a docstring's first paragraph, on one line."""
    paragraph = " ".join(text.strip().split("\n\n")[0].split())
    match = re.search(r"(?<=\S)(?<!e\.g)(?<!i\.e)\.(?=\s|$)", paragraph)
    return paragraph[: match.end()] if match else paragraph


# ----------------------------------------------------------------------------- the reader

@dataclass
class _Module:
    """One parsed source file: its classes, module-level assignments and imported names."""

    name: str
    classes: dict[str, ast.ClassDef]
    assigns: dict[str, ast.expr]
    imports: dict[str, tuple[str, str]]


def _module_path(module: str) -> Path:
    """The source file of ``module`` without importing it (nor, for the package's own
    modules, its parent packages: ``flair_rec.agents`` imports torch)."""
    if module.split(".")[0] == "flair_rec":
        root = Path(__file__).resolve().parent  # flair_rec/
        path = root.joinpath(*module.split(".")[1:])
        return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ConfigError(f"agent module {module!r} not found")
    return Path(spec.origin)


@functools.cache
def _source(module: str) -> _Module:
    tree = ast.parse(_module_path(module).read_text(encoding="utf-8"))
    parsed = _Module(module, {}, {}, {})
    package = module.rpartition(".")[0]
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            parsed.classes[node.name] = node
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(
                node.targets[0], ast.Name):
            parsed.assigns[node.targets[0].id] = node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value:
            parsed.assigns[node.target.id] = node.value
        elif isinstance(node, ast.ImportFrom) and node.module is not None:
            base = node.module if not node.level else ".".join(
                [*package.split(".")[: len(package.split(".")) - node.level + 1], node.module])
            for alias in node.names:
                parsed.imports[alias.asname or alias.name] = (base, alias.name)
    return parsed


def _class_attribute(module: str, cls: str, attribute: str) -> Any:
    """The value class ``cls`` of ``module`` (or its nearest base that sets it) gives
    ``attribute``, evaluated from the source."""
    node = _source(module).classes[cls]
    for statement in node.body:
        target = (statement.targets[0] if isinstance(statement, ast.Assign)
                  and len(statement.targets) == 1 else getattr(statement, "target", None))
        value = getattr(statement, "value", None)
        if isinstance(target, ast.Name) and target.id == attribute and value is not None:
            return _evaluate(module, value, f"{cls}.{attribute}")
    for base in node.bases:
        found = _resolve_class(module, base)
        if found is not None:
            try:
                return _class_attribute(*found, attribute)
            except AttributeError:
                continue
    raise AttributeError(f"{module}:{cls} declares no {attribute}")


def _resolve_class(module: str, expr: ast.expr) -> tuple[str, str] | None:
    """(module, class) of a base-class expression, when it is one of ours."""
    if not isinstance(expr, ast.Name):
        return None
    source = _source(module)
    if expr.id in source.classes:
        return module, expr.id
    if expr.id in source.imports:  # a base class of the package's (agents.base, an agent)
        origin, name = source.imports[expr.id]
        if origin.split(".")[0] == "flair_rec" and name in _source(origin).classes:
            return origin, name
    return None


def _evaluate(module: str, expr: ast.expr, where: str) -> Any:
    """A declaration's value: literals, tuples (with ``*`` items), module constants
    (imported ones too) and ``Base.ATTRIBUTE``."""
    if isinstance(expr, ast.Constant):
        return expr.value
    if isinstance(expr, ast.Tuple | ast.List):
        out: list = []
        for item in expr.elts:
            if isinstance(item, ast.Starred):
                out.extend(_evaluate(module, item.value, where))
            else:
                out.append(_evaluate(module, item, where))
        return tuple(out)
    source = _source(module)
    if isinstance(expr, ast.Name):
        if expr.id in source.assigns:
            return _evaluate(module, source.assigns[expr.id], where)
        if expr.id in source.imports:
            origin, name = source.imports[expr.id]
            return _evaluate(origin, ast.Name(id=name), where)
    if isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name):
        found = _resolve_class(module, expr.value)
        if found is not None:
            return _class_attribute(*found, expr.attr)
    raise ConfigError(f"{module}: {where} = {ast.unparse(expr)}: the registry reads literals, "
                      f"tuples, constants and Base.ATTRIBUTE only")


__all__ = ["AGENT_CLASSES", "AGENT_NAMES", "ENV_KINDS", "AgentInfo", "agent_class",
           "agent_description", "agent_info", "agent_names", "agent_options",
           "check_agent_name", "first_sentence", "offline_agents", "option_agents",
           "option_applies", "register_agent"]
