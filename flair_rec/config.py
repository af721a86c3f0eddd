"""Training configuration: the frozen ``TrainConfig``, Table 1 presets, overrides.

A run is configured in three layers, each overriding the one before:

1. the per-env preset ``flair_rec/presets/<env>.toml`` (Table 1 of the paper),
2. ``--config FILE.toml`` (same layout as a preset),
3. ``--set key=value`` (dotted keys; values are TOML literals).

Layout of a preset / config file::

    [run]                  # TrainConfig fields (env, agent, steps, seed, ...)
    steps = 640000
    [env]                  # keyword arguments of the environment (make_vector)
    num_items = 10000
    [agent]                # AgentConfig fields
    k = 4

``--set steps=1000`` and ``--set run.steps=1000`` both set a run field;
``--set env.num_items=500`` and ``--set agent.k=3`` set the tables.

Every key is checked in every layer: an unknown key (run field, AgentConfig
field, or keyword argument of the env) or a value of the wrong type is a
one-line ``ConfigError`` naming the key and the value and suggesting the nearest
known key; then :func:`validate_config` checks the ranges (e.g. ``seed >= 0``,
finite learning rates > 0, ``buffer_size >= agent.batch_size``).

An [agent] option the user sets (``--set agent.x=V``, a ``--config`` file) must apply to
the run's agent (its declared options, ``flair_rec.registry.option_agents``;
:func:`check_agent_option`): else a one-line ConfigError "--set agent.cem_samples=8: agent
flair has no option cem_samples (it applies to: cem); see flair-rec agents show flair".
The env presets set options for every agent of an env (recsim.toml: FLAIR's critic_target),
and for one agent in an ``[agent.NAME]`` table (``flair_rec.preset_files``), and are not
checked; a config file's value equal to its preset's is a record of the
preset (a run's ``config.toml``), not checked either. The agents ignore options that are
not theirs. :func:`check_table` does the same for the tables of pipeline and experiment
configs.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.resources
import inspect
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:  # Python >= 3.11
    import tomllib
except ImportError:  # pragma: no cover - Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from flair_rec.errors import ConfigError
from flair_rec.preset_files import agent_preset_tables, load_preset
from flair_rec.registry import check_agent_name, option_agents
from flair_rec.spec import AgentConfig, config_arguments
from flair_rec.toml_io import read_toml


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; saved as ``RUN_DIR/config.toml``."""

    env: str = "recsim"
    """Preset name of the environment (recsim, recsim-5k, mine-world, mine-world-small,
    reacher, reacher-d5); names the preset file the run started from."""
    env_id: str = "FlairRec/RecSim-v0"
    """Registered gymnasium id passed to ``flair_rec.envs.make_vector``."""
    agent: str = "flair"
    """Agent name in ``flair_rec.agents.AGENTS`` (flair, dqn-oracle, ddpg-knn, ddpg2-knn,
    savo, sac-knn, joint, flair-no-cascade, flair-diversity, ddpg, td3, cem)."""
    steps: int = 640_000
    """Total environment steps (summed over the vector envs) to train for."""
    num_envs: int = 16
    """Number of sub-environments stepped together (one vector step = num_envs env steps)."""
    seed: int = 0
    """Seeds torch, numpy Generators and the envs; same seed + 1 thread = identical run."""
    warmup_steps: int = 2_000
    """Env steps taken by uniformly random actions (no updates) before learning starts."""
    updates_per_step: int = 1
    """Gradient updates per vector step once the warm-up is over."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions."""
    eval_every: int = 20_000
    """Run evaluation episodes (no exploration) every this many env steps; 0 = only at the end."""
    eval_episodes: int = 16
    """Episodes per evaluation, on a separate eval vector env with its own seed."""
    eval_envs: int = 8
    """Number of sub-environments of the eval vector env."""
    reference_episodes: int = 32
    """Episodes used to measure the random-policy and reference returns at the start."""
    checkpoint_every: int = 50_000
    """Write ``checkpoint.pt`` every this many env steps (and at the end); 0 = only at the end."""
    keep_checkpoints: bool = False
    """Also keep every checkpoint as ``checkpoint-<global_step>.pt`` beside ``checkpoint.pt``
    (a hard link of it, else a copy; written atomically), to look at the policy early and late
    in training (``flair-rec experiment picture RUN/checkpoint-<step>.pt``)."""
    log_decisions: bool = True
    """Write every training and evaluation decision to ``RUN_DIR/slates/``."""
    diagnostics: bool = True
    """At each evaluation of an env that knows item values (RecSim), store retrieval
    diagnostics with it (``flair_rec.diagnostics``: best-candidate value, rank, top-10
    share, selection hit rate, the selection Q's catalog arg-max value, collapse)."""
    rows_per_part: int = 100_000
    """Decision-log rows per Parquet part file."""
    threads: int = 1
    """torch intra-op threads (faiss always gets 1)."""
    catalog: str = ""
    """Path of an ``items.parquet`` catalog for RecSim ("" = generated items)."""
    embedding_cols: list[str] = field(default_factory=list)
    """Numeric columns of ``catalog`` that form the embedding, names or globs (``emb_*``);
    empty: the ``embedding`` list column."""
    id_col: str = "item_id"
    """The id column of ``catalog`` (int64 or string ids)."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    """The ``[env]`` table: keyword arguments of the environment."""
    agent_config: dict[str, Any] = field(default_factory=dict)
    """The ``[agent]`` table: AgentConfig fields overriding the agent's defaults."""

    def to_dict(self) -> dict[str, Any]:
        """The TOML layout: ``{"run": {...}, "env": {...}, "agent": {...}}``."""
        run = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
               if f.name not in ("env_kwargs", "agent_config")}
        return {"run": run, "env": dict(self.env_kwargs), "agent": dict(self.agent_config)}

    @property
    def vector_steps(self) -> int:
        """Number of vector steps the whole run takes (``ceil(steps / num_envs)``)."""
        return math.ceil(self.steps / self.num_envs)


RUN_FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(TrainConfig) if f.name not in ("env_kwargs", "agent_config")
)


def _chosen_agent(agent: str | None, file_layer: dict[str, Any],
                  set_pairs: list[tuple[str, Any]], preset: dict[str, Any]) -> str:
    """The run's agent as the layers will resolve it (explicit > --set > file > preset)."""
    if agent is not None:
        return agent
    for key, value in reversed(set_pairs):
        if key in ("agent", "run.agent") and isinstance(value, str):
            return value
    for layer in (file_layer, preset):
        name = layer.get("run", {}).get("agent")
        if isinstance(name, str):
            return name
    return TrainConfig.agent


# ----------------------------------------------------------------------------- resolution

def parse_set(item: str) -> tuple[str, Any]:
    """``"agent.k=3"`` -> ``("agent.k", 3)``; values are TOML literals, bare words strings."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value")
    key, raw = item.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as nonlinear or a path
    except ValueError:  # an integer of more than 4300 digits
        raise ConfigError(f"--set {key}: a number of {len(raw)} characters is out of range"
                          ) from None
    return key, value


def _agent_fields() -> dict[str, Any]:
    """AgentConfig field defaults (name -> default), of every agent: which of them apply
    to an agent is :func:`check_agent_option`'s question."""
    out = {}
    for f in dataclasses.fields(AgentConfig):
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
        else:
            out[f.name] = None
    return out


def check_agent_option(where: str, key: str, agent: str) -> None:
    """ConfigError when the AgentConfig field ``key`` (a known one) is no option of ``agent``:
    "WHERE: agent flair has no option cem_samples (it applies to: cem); see ..."."""
    agents = option_agents(key)
    if agents is not None and agent not in agents:
        raise ConfigError(f"{where}: agent {agent} has no option {key} (it applies to: "
                          f"{', '.join(agents)}); see flair-rec agents show {agent}")


def agent_sets(agent: str, sets: Iterable[str]) -> list[str]:
    """``--set`` items without the ``agent.x=V`` of options ``agent`` does not read: one list
    of settings shared by runs of several agents (tests, benchmarks), as a grid-wide [set]."""
    out = []
    for item in sets:
        table, _, name = item.split("=", 1)[0].strip().partition(".")
        if table == "agent" and name and option_agents(name) is not None \
                and agent not in option_agents(name):  # type: ignore[operator]
            continue
        out.append(item)
    return out


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def unknown_key_error(where: str, key: str, value: Any, known: Iterable[str],
                      what: str = "key") -> ConfigError:
    """One line naming the key and its value, with the nearest known key (difflib)."""
    known = sorted(known)
    close = difflib.get_close_matches(key, known, n=1, cutoff=0.6)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"{where} = {_show(value)}: unknown {what} {key!r}{hint} "
                       f"(valid: {', '.join(known) or 'none'})")


def check_table(where: str, table: Any, schema: dict[str, Any]) -> dict[str, Any]:
    """Check a config table against ``schema`` (key -> type or tuple of types).

    ConfigError naming ``where.key`` and the value for an unknown key (with the nearest
    known one) or a value of another type; ints are accepted where floats are expected.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where} = {_show(table)}: expected a table, got "
                          f"{type(table).__name__}")
    for key, value in table.items():
        if key not in schema:
            raise unknown_key_error(f"{where}.{key}", key, value, schema)
        kinds = schema[key] if isinstance(schema[key], tuple) else (schema[key],)
        if float in kinds:
            kinds = (*kinds, int)
        if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
            names = " or ".join(k.__name__ for k in schema[key]) if isinstance(
                schema[key], tuple) else schema[key].__name__
            raise ConfigError(f"{where}.{key} = {_show(value)}: expected {names}, got "
                              f"{type(value).__name__}")
        if isinstance(value, float) and math.isnan(value):
            raise ConfigError(f"{where}.{key} = nan: expected a number")
    return table


def _check_type(where: str, value: Any, expected: Any) -> Any:
    """Coerce int -> float; ConfigError when ``value`` does not fit ``expected``'s type."""
    if expected is None:
        return value
    if isinstance(expected, bool):
        ok = isinstance(value, bool)
    elif isinstance(expected, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(expected, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(expected, str):
        ok = isinstance(value, str)
    elif isinstance(expected, list | tuple):
        ok = isinstance(value, list | tuple)
        value = list(value) if ok else value
    else:
        ok = True
    if not ok:
        raise ConfigError(f"{where} = {_show(value)}: expected {type(expected).__name__}, "
                          f"got {type(value).__name__}")
    if isinstance(value, float) and math.isnan(value):
        raise ConfigError(f"{where} = nan: expected a number")
    _check_int64(where, value)
    return value


INT64_MAX = 2**63 - 1


def _check_int64(where: str, value: Any) -> None:
    """Counts, sizes and seeds end up in int64 columns, numpy arrays and C++ (faiss, torch):
    an integer beyond int64 (``--steps 10**30``, ``agent.k = 10**20``) is refused here, in one
    line, not by a C++ backtrace or a run that never ends."""
    values = value if isinstance(value, list | tuple) else [value]
    for item in values:
        if isinstance(item, int) and not isinstance(item, bool) and not (
                -INT64_MAX - 1 <= item <= INT64_MAX):
            digits = int(item.bit_length() * math.log10(2)) + 1
            raise ConfigError(f"{where}: an integer of {digits} digits is out of range "
                              f"(at most 2**63 - 1 = {INT64_MAX})")


def env_fields(env_id: str) -> dict[str, Any] | None:
    """Keyword arguments the env ``env_id`` takes, with their defaults (None: unknown).

    From the signatures of its entry points (and, where they take ``**kwargs``, the
    fields of their ``kwargs_config`` dataclass, e.g. RecSim's ``RecSimConfig``).
    """
    try:
        import gymnasium as gym

        import flair_rec.envs  # noqa: F401 - registers the ids

        spec = gym.spec(env_id)
    except Exception:  # noqa: BLE001 - an unregistered id is reported by the env itself
        return None
    out: dict[str, Any] = {}
    for entry in (spec.entry_point, spec.vector_entry_point):
        if entry is None:
            continue
        if isinstance(entry, str):
            module, _, name = entry.partition(":")
            try:
                cls = getattr(importlib.import_module(module), name)
            except (ImportError, AttributeError):
                return None
        else:
            cls = entry
        for param in inspect.signature(cls.__init__).parameters.values():
            if param.kind is param.VAR_KEYWORD:
                config_class = getattr(cls, "kwargs_config", None)
                if config_class is None:
                    return None  # takes anything
                for f in dataclasses.fields(config_class):
                    out.setdefault(f.name, None if f.default is dataclasses.MISSING
                                   else f.default)
            elif param.name not in ("self", "num_envs") and param.kind is not param.VAR_POSITIONAL:
                out.setdefault(param.name,
                               None if param.default is inspect.Parameter.empty else param.default)
    for name in ("catalog", "render_mode"):  # set by flair-rec itself, not by the config
        out.pop(name, None)
    return out


def _apply_layer(merged: dict[str, dict[str, Any]], layer: dict[str, Any], origin: str,
                 agent_fields: dict[str, Any] | None, strict: bool = False) -> None:
    for table, values in layer.items():
        if table == "catalog":
            # a run's config.toml records the catalog it trained on (path, num_items, dim,
            # ...): a record, not a setting; the catalog is chosen by run.catalog
            continue
        if table not in ("run", "env", "agent"):
            raise ConfigError(f"{origin}: unknown table [{table}]; valid: [run], [env], [agent]")
        if not isinstance(values, dict):
            raise ConfigError(f"{origin}: {table!r} must be a table")
        for key, value in values.items():
            _set_one(merged, table, key, value, origin, agent_fields, strict)


def _set_one(merged: dict[str, dict[str, Any]], table: str, key: str, value: Any, origin: str,
             agent_fields: dict[str, Any] | None, strict: bool = False) -> None:
    where = f"{origin}: {table}.{key}"
    if table == "run":
        if key in ("env_kwargs", "agent_config") or key not in RUN_FIELDS:
            raise unknown_key_error(where, key, value, RUN_FIELDS, "run key")
        default = getattr(TrainConfig(), key)
        if key == "embedding_cols" and isinstance(value, str):  # "emb_*" or "a,b,c"
            value = [part.strip() for part in value.split(",") if part.strip()]
        merged["run"][key] = _check_type(where, value, default)
    elif table == "agent":
        if agent_fields is not None:
            if key not in agent_fields:
                raise unknown_key_error(where, key, value, agent_fields, "agent key")
            value = _check_type(where, value, agent_fields[key])
        merged["agent"][key] = value
    else:  # env kwargs: checked against the env's keyword arguments and the preset's values
        known = env_fields(merged["run"].get("env_id", TrainConfig.env_id)) if strict else None
        if known is not None and key not in known:
            raise unknown_key_error(where, key, value, known, "env key")
        if key in merged["env"]:
            value = _check_type(where, value, merged["env"][key])
        elif known is not None and known[key] is not None:
            value = _check_type(where, value, known[key])
        merged["env"][key] = value


def resolve_config(env: str | None = None, *, agent: str | None = None,
                   config_file: str | Path | None = None, sets: list[str] | None = None,
                   **run_overrides: Any) -> TrainConfig:
    """Preset of ``env`` <- ``config_file`` <- ``sets`` <- explicit ``run_overrides``.

    ``env`` None takes it from the config file (``[run] env``) or defaults to recsim.
    ``run_overrides`` with value None are ignored (unset CLI options).
    """
    file_layer = read_toml(config_file) if config_file is not None else {}
    if env is None:
        env = file_layer.get("run", {}).get("env") or "recsim"
    set_pairs = [parse_set(item) for item in sets or []]
    for key, value in set_pairs:  # --set env=... / run.env=... picks the preset too
        if key in ("env", "run.env") and isinstance(value, str):
            env = value
    merged: dict[str, dict[str, Any]] = {"run": {}, "env": {}, "agent": {}}
    agent_fields = _agent_fields()
    preset = load_preset(env)
    per_agent = agent_preset_tables(preset, f"preset {env}")
    chosen = check_agent_name(_chosen_agent(agent, file_layer, set_pairs, preset))
    _apply_layer(merged, preset, f"preset {env}", agent_fields, strict=True)
    if chosen in per_agent:
        _apply_layer(merged, {"agent": per_agent[chosen]}, f"preset {env} [agent.{chosen}]",
                     agent_fields, strict=True)
    preset_agent = dict(merged["agent"])
    user_set: dict[str, str] = {}  # agent option -> where the user set it (checked below)
    if file_layer:
        _apply_layer(merged, file_layer, str(config_file), agent_fields, strict=True)
        file_agent = file_layer.get("agent", {})
        for key, value in file_agent.items() if isinstance(file_agent, dict) else ():
            # a value the preset sets too is a record of it (a run's saved config.toml)
            if key not in preset_agent or merged["agent"][key] != preset_agent[key]:
                user_set[key] = f"{config_file}: agent.{key} = {_show(value)}"
    for item, (key, _value) in zip(sets or [], set_pairs, strict=True):
        if key.startswith("agent."):
            user_set[key.partition(".")[2]] = f"--set {item.strip()}"
    for key, value in set_pairs:
        table, _, name = key.partition(".")
        if not name:
            table, name = "run", key
        elif table not in ("run", "env", "agent"):
            raise ConfigError(f"--set {key}: unknown table {table!r}; valid: run, env, agent "
                              f"(or a bare run key: {', '.join(RUN_FIELDS)})")
        _set_one(merged, table, name, value, "--set", agent_fields, strict=True)
    for key, value in run_overrides.items():
        if value is not None:
            _set_one(merged, "run", key, value, "option", agent_fields, strict=True)
    merged["run"]["env"] = env
    merged["run"]["agent"] = chosen  # what the layers set, in their order (_chosen_agent)
    for key, where in user_set.items():
        check_agent_option(where, key, chosen)
    config = TrainConfig(**merged["run"], env_kwargs=merged["env"],
                         agent_config=merged["agent"])
    validate_config(config)
    return config


def config_from_dict(data: dict[str, Any], origin: str) -> TrainConfig:
    """Rebuild a TrainConfig from its ``to_dict`` layout (e.g. a saved config.toml)."""
    merged: dict[str, dict[str, Any]] = {"run": {}, "env": {}, "agent": {}}
    _apply_layer(merged, data, origin, None)
    return TrainConfig(**merged["run"], env_kwargs=merged["env"], agent_config=merged["agent"])


def validate_config(config: TrainConfig) -> None:
    """Range checks on run fields; ConfigError names the field and value."""
    check_agent_name(config.agent)
    positive = ("steps", "num_envs", "buffer_size", "eval_episodes", "eval_envs", "threads",
                "rows_per_part")
    for name in positive:
        if getattr(config, name) <= 0:
            raise ConfigError(f"{name} = {getattr(config, name)}: must be > 0")
    for name in ("warmup_steps", "updates_per_step", "eval_every", "checkpoint_every",
                 "reference_episodes"):
        if getattr(config, name) < 0:
            raise ConfigError(f"{name} = {getattr(config, name)}: must be >= 0")
    if config.catalog and not Path(config.catalog).is_file():
        raise ConfigError(f"catalog = {config.catalog!r}: file not found")
    if not config.catalog and (config.embedding_cols or config.id_col != "item_id"):
        what = "embedding_cols" if config.embedding_cols else "id_col"
        raise ConfigError(f"{what} = {_show(getattr(config, what))}: only with a catalog "
                          f"(--catalog items.parquet)")
    if not all(isinstance(c, str) and c for c in config.embedding_cols):
        raise ConfigError(f"embedding_cols = {_show(config.embedding_cols)}: expected column "
                          f"names or globs")
    if not config.id_col:
        raise ConfigError("id_col = '': expected a column name")
    if not 0 <= config.seed <= MAX_SEED:
        raise ConfigError(f"seed = {config.seed}: must be in 0..{MAX_SEED}")
    _check_env_id(config.env_id)
    _validate_agent(config)
    _check_catalog_limits(config)


def _check_env_id(env_id: str) -> None:
    """``run.env_id`` must name a registered environment (else gymnasium's NameNotFound,
    naming neither the key nor the valid ids, came at env creation)."""
    try:
        import gymnasium as gym

        import flair_rec.envs  # noqa: F401 - registers the ids
    except ImportError:  # an install without the train extra: training says so itself
        return
    try:
        gym.spec(env_id)
    except gym.error.Error:
        ours = sorted(name for name in gym.registry if name.startswith("FlairRec/"))
        close = difflib.get_close_matches(env_id, ours, n=1, cutoff=0.6)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ConfigError(f"env_id = {_show(env_id)}: not a registered environment{hint} "
                          f"(flair-rec registers: {', '.join(ours)}; see flair-rec envs list)"
                          ) from None


def catalog_size(config: TrainConfig) -> tuple[int, str] | None:
    """``(N, where N comes from)`` of the run's item catalog: the catalog file's rows (its
    Parquet footer only) or the env's ``num_items``; None for envs without one."""
    if config.catalog:
        import pyarrow.parquet as pq

        try:
            return pq.read_metadata(config.catalog).num_rows, f"catalog {config.catalog}"
        except Exception:  # noqa: BLE001 - an unreadable file is reported when it is read
            return None
    if "num_items" in config.env_kwargs:
        return int(config.env_kwargs["num_items"]), "env.num_items"
    default = (env_fields(config.env_id) or {}).get("num_items")
    return (int(default), f"{config.env_id}'s default num_items") if isinstance(
        default, int) else None


def _check_catalog_limits(config: TrainConfig) -> None:
    """Limits that depend on the catalog, checked before anything starts: ``agent.k`` at most
    the number of items (more candidates than items was a 60 GiB allocation or a run that
    never printed a line)."""
    k = config.agent_config.get("k", _agent_fields()["k"])
    if not isinstance(k, int):
        return
    size = catalog_size(config)
    if size is not None and k > size[0]:
        raise ConfigError(f"agent.k = {k}: more candidates per decision than the {size[0]} "
                          f"items of {size[1]}; agent.k must be at most {size[0]}")


MAX_SEED = 2**32 - 1  # numpy's legacy seeding and gymnasium's take at most 32 bits here
_POSITIVE_AGENT_FLOATS = ("lr", "actor_lr", "critic_lr", "init_std")
_POSITIVE_AGENT_INTS = ("k", "batch_size", "encoder_dim", "tower_dim", "obs_embed_dim",
                        "obs_hidden", "oracle_chunk", "anchor_neighbours", "anchor_rows",
                        "policy_delay", "cem_samples", "cem_elites", "cem_iterations")
_UNIT_AGENT_FLOATS = ("gamma", "epsilon_start", "epsilon_end")


def _validate_agent(config: TrainConfig) -> None:
    """Ranges of the agent table (what a typo or a nan would otherwise turn into a generic
    ValueError, or a run without updates)."""
    agent = config.agent_config
    for key, value in agent.items():
        where = f"agent.{key} = {_show(value)}"
        if isinstance(value, float) and not math.isfinite(value) and key != "grad_clip":
            raise ConfigError(f"{where}: must be a finite number")
        if key in _POSITIVE_AGENT_FLOATS and not value > 0:
            raise ConfigError(f"{where}: must be > 0")
        if key in _POSITIVE_AGENT_INTS and not value >= 1:
            raise ConfigError(f"{where}: must be >= 1")
        if key in _UNIT_AGENT_FLOATS and not 0.0 <= value <= 1.0:
            raise ConfigError(f"{where}: must be in [0, 1]")
        if key == "tau" and not 0.0 < value <= 1.0:
            raise ConfigError(f"{where}: must be in (0, 1]")
        if key.endswith("_hidden") and isinstance(value, list | tuple) and not all(
                isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value):
            raise ConfigError(f"{where}: must be a list of layer sizes >= 1")
    # the checks across options (AgentConfig.__post_init__: the logistic link with gamma > 0,
    # more CEM elites than samples, ...) before anything is written, not when the agent is built
    AgentConfig(**config_arguments(agent))
    batch_size = agent.get("batch_size", _agent_fields().get("batch_size"))
    if isinstance(batch_size, int) and config.buffer_size < batch_size:
        raise ConfigError(f"buffer_size = {config.buffer_size}: smaller than agent.batch_size = "
                          f"{batch_size}, so no update could ever run")
