"""Which AgentConfig options apply to which agent (each agent's declared ``OPTIONS`` and
``OFFLINE_OPTIONS``, read by ``flair_rec.registry``): the declarations are checked against
what every agent really reads, and what a user sets is checked against them (``--set
agent.x``, a ``--config`` file, experiment grids)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from flair_rec.errors import ConfigError
from flair_rec.registry import AGENT_NAMES, agent_info, agent_options, offline_agents
from flair_rec.spec import OFFLINE_SAFEGUARD_OPTIONS, SHARED_OPTIONS, AgentConfig, field_docs

FIELDS = tuple(f.name for f in dataclasses.fields(AgentConfig))
# Read by the training loop for every agent (the batch it samples), not by the agents.
TRAINER_READS = {"batch_size"}


def test_the_declarations_name_fields_once():
    assert set(SHARED_OPTIONS) <= set(FIELDS)
    own = {}
    for name in AGENT_NAMES:
        info = agent_info(name)
        declared = info.options + info.offline_options
        assert len(set(declared)) == len(declared), name
        assert not set(declared) & set(SHARED_OPTIONS), name
        own[name] = set(declared)
    everyone = set.intersection(*own.values())
    assert not everyone, f"{sorted(everyone)} apply to every agent: make them SHARED_OPTIONS"
    assert offline_agents() == ("flair",)
    assert set(field_docs()) == set(FIELDS)  # every field has its docstring


# ----------------------------------------------------------------------------- recording

_READ: set[str] = set()
_QUIET = [0]


class RecordingConfig(AgentConfig):
    """An AgentConfig that records the fields read on it (``dataclasses.replace`` keeps the
    subclass). Its own validation and copies do not count; on a copy made by ``replace``
    the fields the copy overrides are not the user's, and reading them does not count."""

    def __post_init__(self) -> None:
        _QUIET[0] += 1
        try:
            super().__post_init__()
        finally:
            _QUIET[0] -= 1

    def __getattribute__(self, name: str):
        if name in FIELDS and not _QUIET[0] and name not in object.__getattribute__(
                self, "__dict__").get("_overridden", ()):
            _READ.add(name)
        return object.__getattribute__(self, name)

    def replace(self, **changes):
        _QUIET[0] += 1
        try:
            new = dataclasses.replace(self, **changes)
        finally:
            _QUIET[0] -= 1
        overridden = frozenset(changes) | self.__dict__.get("_overridden", frozenset())
        object.__setattr__(new, "_overridden", overridden)
        return new


# Non-default settings that open branches the defaults do not take: the two-tower forms
# read tower_*; TD3's changes (agent.td3) read policy_delay and target_noise*; FLAIR's
# offline update (agent.update(batch, offline=True), what flair_rec.offline's trainer
# calls) reads the offline options.
VARIANTS = ({}, {"selection_form": "two-tower", "critic_form": "two-tower", "tower_skip": True,
                 "tower_state_hidden": (8,)}, {"td3": ("twin", "smoothing", "delay")})


def _reads(name: str) -> set[str]:
    """Every AgentConfig field ``name`` reads on the env kinds it supports."""
    from support.agents import SMALL, SUPPORTED, replay_batch, tiny_spec

    from flair_rec.agents import make_agent

    reads: set[str] = set()
    for kind in SUPPORTED[name]:
        for variant in VARIANTS:
            spec = tiny_spec(kind)
            _READ.clear()
            agent = make_agent(name, spec=spec, config=RecordingConfig(**SMALL, **variant),
                               seed=3)
            obs = np.random.default_rng(1).random((5, *spec.obs_shape), dtype=np.float32)
            agent.act(obs, explore=True, step=10)
            agent.act(obs, explore=False, step=10)
            batch = replay_batch(agent, spec)
            agent.update(batch)
            if name in offline_agents() and spec.discrete:
                agent.update(batch, offline=True)
            reads |= _READ
    return reads


@pytest.fixture(scope="module")
def reads() -> dict[str, set[str]]:
    pytest.importorskip("torch")
    return {name: _reads(name) for name in AGENT_NAMES}


def test_offline_agents_take_the_offline_safeguard_of_their_config(reads):
    # the offline update reads the safeguard; with "cql+bc" it reads every offline option
    for name in offline_agents():
        assert "offline_safeguard" in reads[name]
    from support.agents import SMALL, replay_batch, tiny_spec

    from flair_rec.agents import make_agent

    spec = tiny_spec("m1")
    agent = make_agent("flair", spec=spec, seed=3,
                       config=RecordingConfig(**SMALL, offline_safeguard="cql+bc"))
    batch = replay_batch(agent, spec)
    _READ.clear()
    agent.update(batch, offline=True)
    assert set(OFFLINE_SAFEGUARD_OPTIONS) <= _READ


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_every_option_an_agent_reads_is_declared_for_it(reads, name):
    undeclared = sorted(reads[name] - set(agent_options(name)))
    assert undeclared == [], f"{name} reads {undeclared}: declare it in its OPTIONS"


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_every_option_declared_for_an_agent_is_read_by_it(reads, name):
    offline = {"cql_alpha", "cql_samples", "bc_alpha"}  # read under their safeguard only
    extra = offline if name in offline_agents() else set()
    unread = sorted(set(agent_options(name)) - reads[name] - TRAINER_READS - extra)
    assert unread == [], f"{name} never reads {unread}: remove it from its OPTIONS"


def test_shared_options_are_read_by_every_agent(reads):
    for name in AGENT_NAMES:
        assert set(SHARED_OPTIONS) - TRAINER_READS <= reads[name], name


def test_the_trainer_reads_batch_size():
    from pathlib import Path

    source = (Path(__file__).resolve().parents[1] / "flair_rec" / "training" / "loop.py")
    assert "self.agent_config.batch_size" in source.read_text()


# ----------------------------------------------------------------------------- config checks

def test_an_option_of_another_agent_is_a_config_error():
    from flair_rec.config import resolve_config

    with pytest.raises(ConfigError) as info:
        resolve_config("recsim", agent="flair", sets=["agent.cem_samples=8"])
    assert str(info.value) == ("--set agent.cem_samples=8: agent flair has no option "
                               "cem_samples (it applies to: cem); see flair-rec agents show "
                               "flair")
    assert resolve_config("recsim", agent="cem", sets=["agent.cem_samples=8"]).agent_config[
        "cem_samples"] == 8
    # the agent may come from --set agent=... too
    with pytest.raises(ConfigError, match="agent ddpg has no option k "):
        resolve_config("reacher", sets=["agent=ddpg", "agent.k=2"])


def test_a_config_file_is_checked_against_the_agent(tmp_path):
    from flair_rec.config import resolve_config

    path = tmp_path / "c.toml"
    path.write_text('[run]\nagent = "ddpg-knn"\n[agent]\ncritic_target = "td"\n')
    with pytest.raises(ConfigError) as info:
        resolve_config("recsim", config_file=path)
    assert str(info.value).startswith(f"{path}: agent.critic_target = 'td': agent ddpg-knn "
                                      f"has no option critic_target (it applies to: flair, ")
    # a value the env's preset sets is a record of it (a run's config.toml), not an error
    path.write_text('[run]\nagent = "ddpg-knn"\n[agent]\ncritic_target = "selection"\n')
    assert resolve_config("recsim", config_file=path).agent == "ddpg-knn"


def test_presets_set_options_of_some_agents_only():
    from flair_rec.config import resolve_config
    from flair_rec.preset_files import load_preset

    preset = load_preset("recsim")["agent"]
    assert {"critic_target", "selection_anchor"} <= set(preset)
    config = resolve_config("recsim", agent="ddpg-knn")
    assert config.agent_config["critic_target"] == preset["critic_target"]
    from flair_rec.training import build_agent_config

    assert build_agent_config(AgentConfig, config).critic_target == preset["critic_target"]


@pytest.mark.parametrize("env", ["recsim", "recsim-5k", "recsim-100k", "recsim-1m"])
def test_a_preset_sets_options_for_one_agent_in_its_agent_table(env):
    """The RecSim presets' ``[agent.flair]`` (and its ablations') tables give those agents
    the logistic link; every other agent keeps the default; the user's layers override it."""
    from flair_rec.config import resolve_config

    def link(**kwargs):
        return resolve_config(env, **kwargs).agent_config.get("selection_link", "identity")

    for name in ("flair", "flair-no-cascade", "flair-diversity"):
        assert link(agent=name) == "logistic"
    assert link() == "logistic"  # flair is the default agent
    for name in ("ddpg-knn", "ddpg2-knn", "savo", "dqn-oracle", "joint"):
        assert link(agent=name) == "identity"
    assert link(sets=["agent=savo"]) == "identity"  # the agent chosen by --set
    assert link(sets=["agent.selection_link=identity"]) == "identity"
    with pytest.raises(ConfigError, match=r"needs agent.gamma=0, got gamma=0.9 .*"
                                          r"--set agent.selection_link=identity"):
        resolve_config(env, sets=["agent.gamma=0.9"])
    config = resolve_config(env, sets=["agent.gamma=0.9", "agent.selection_link=identity"])
    assert config.agent_config["gamma"] == 0.9


def test_a_preset_that_extends_another_is_the_base_with_its_own_values():
    """recsim-5k / -100k / -1m are ``extends = "recsim"`` plus what they change."""
    from flair_rec.preset_files import load_preset

    base = load_preset("recsim")
    changes = {"recsim-5k": {"env": {"num_items": 5000, "dim": 60}},
               "recsim-100k": {"env": {"num_items": 100_000}, "agent": {"index_kind": "ivf"}},
               "recsim-1m": {"env": {"num_items": 1_000_000},
                             "agent": {"index_kind": "ivf", "index_nprobe": 32}}}
    for env, change in changes.items():
        preset = load_preset(env)
        assert "extends" not in preset
        expected = {table: {**values, **change.get(table, {})} for table, values in base.items()}
        assert preset == expected, env
        assert preset["agent"]["flair"] == {"selection_link": "logistic"}  # nested, inherited


def test_an_agent_table_of_a_preset_names_a_registered_agent():
    from flair_rec.preset_files import agent_preset_tables

    preset = {"agent": {"k": 4, "flair": {"k": 3}, "flairr": {"k": 2}}}
    with pytest.raises(ConfigError, match=r"^preset x: \[agent.flairr\]: unknown agent "
                                          r"'flairr'; did you mean 'flair'"):
        agent_preset_tables(preset, "preset x")


@pytest.mark.parametrize("agent", ["ddpg-knn", "flair"])
def test_a_saved_run_config_resolves_again(tmp_path, agent):
    from flair_rec.config import config_from_dict, resolve_config
    from flair_rec.toml_io import dumps_toml

    config = resolve_config("recsim", agent=agent, sets=["agent.k=3"])
    path = tmp_path / "config.toml"
    path.write_text(dumps_toml(config.to_dict()))
    again = resolve_config(config_file=path)
    assert again == config
    assert config_from_dict(config.to_dict(), "config.toml") == config


GRID = """
[experiment]
name = "t"
envs = ["recsim"]
agents = ["flair", "ddpg-knn"]
steps = 100
seeds = 1

[set]
"agent.critic_target" = "td"
"agent.k" = 3

[variant.flair-shared]
agent = "flair"
set = { "agent.cascade_init" = "shared" }
"""


def test_grid_wide_sets_pass_each_run_only_its_agents_options(tmp_path):
    from flair_rec.pipelines.experiment import expand_grid, load_experiment_config

    path = tmp_path / "grid.toml"
    path.write_text(GRID)
    config = load_experiment_config(path)
    runs = {run.label: dict(run.sets) for run in expand_grid(config)}
    assert runs["flair"] == {"agent.critic_target": "td", "agent.k": 3}
    assert runs["ddpg-knn"] == {"agent.k": 3}
    assert runs["flair-shared"]["agent.cascade_init"] == "shared"
    # an agent's or a variant's own sets are that agent's: checked, not filtered
    path.write_text(GRID.replace('agent = "flair"', 'agent = "ddpg-knn"'))
    with pytest.raises(ConfigError, match="run recsim/flair-shared/seed-0: --set "
                       'agent.cascade_init="shared": agent ddpg-knn has no option'):
        load_experiment_config(path)
    # a typo in a grid-wide set is still an unknown key
    path.write_text(GRID.replace('"agent.k" = 3', '"agent.kk" = 3'))
    with pytest.raises(ConfigError, match="unknown agent key 'kk'"):
        load_experiment_config(path)


# ----------------------------------------------------------------------------- the CLI

def _cli(*args: str):
    """``flair-rec ARGS`` in this process (``test_agents_commands_do_not_import_torch`` needs
    a fresh interpreter and starts its own child)."""
    from support.cli import run_cli

    return run_cli(*args)


def test_cli_option_of_another_agent_is_one_error_line(tmp_path):
    from support.cli import one_error_line

    done = _cli("train", "--agent", "flair", "--steps", "10", "--out", tmp_path / "run",
                "--set", "agent.cem_samples=8")
    assert done.returncode == 2
    assert one_error_line(done) == ("error: --set agent.cem_samples=8: agent flair has no "
                                    "option cem_samples (it applies to: cem); see flair-rec "
                                    "agents show flair")
    config = tmp_path / "c.toml"
    config.write_text("[agent]\ncem_elites = 3\n")
    done = _cli("train", "--agent", "ddpg-knn", "--config", config, "--out", tmp_path / "run")
    assert done.returncode == 2
    one_error_line(done, f"{config}: agent.cem_elites = 3: agent ddpg-knn has no option "
                   "cem_elites (it applies to: cem)")
    assert not (tmp_path / "run").exists()


def test_agents_list_and_show():
    from support.cli import run_main

    from flair_rec.registry import AGENT_NAMES

    code, out, _ = run_main("agents", "list")
    assert code == 0
    lines = out.splitlines()
    assert [line.split()[0] for line in lines] == list(AGENT_NAMES)
    assert lines[0].split(None, 1)[1] == ("Cascaded actor-critic retrieval of k queries + "
                                          "selection Q-network.")
    code, out, _ = run_main("agents", "show", "cem")
    assert code == 0
    assert out.splitlines()[0].startswith("cem: A TD-trained critic")
    names = [line.split()[0] for line in out.splitlines() if line.startswith("  ")]
    assert set(names) == set(agent_options("cem"))
    assert "  cem_samples" in out and "selection_anchor" not in out
    row = next(line for line in out.splitlines() if line.startswith("  cem_samples"))
    assert row.split()[:3] == ["cem_samples", "=", "64"]
    assert "CEM: actions sampled from the search Gaussian at each iteration" in row
    code, out, _ = run_main("agents", "show", "flair")
    assert "[training from logs]" in out and "cem_samples" not in out
    assert '  selection_hidden   = [64, 32]' in out


def test_agents_show_unknown_name_is_one_error_line():
    from support.cli import one_error_line

    done = _cli("agents", "show", "flar")
    assert done.returncode == 2
    one_error_line(done, "unknown agent 'flar'; did you mean 'flair'?")


def test_agents_commands_do_not_import_torch():
    import subprocess
    import sys

    code = ("import sys\nfrom flair_rec.cli.main import main\n"
            "for args in (['agents', 'list'], ['agents', 'show', 'savo']):\n"
            "    try:\n        main(args)\n    except SystemExit as exc:\n"
            "        assert not exc.code, exc.code\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr


def test_agent_sets_keeps_only_the_agents_options():
    from flair_rec.config import agent_sets

    sets = ["steps=10", "agent.k=2", "agent.encoder_dim=8", "env.dim=4", "agent.kk=1"]
    assert agent_sets("ddpg-knn", sets) == ["steps=10", "agent.k=2", "env.dim=4", "agent.kk=1"]
    assert agent_sets("ddpg", sets) == ["steps=10", "env.dim=4", "agent.kk=1"]
    assert agent_sets("flair", sets) == sets
