"""Adding an agent is its file plus one registry line (docs/architecture.md "Adding an
agent"): a toy agent written to a file of its own and registered by one line is listed and
shown by the CLI, has its options checked, trains, checkpoints and resumes, and is refused
by export as it declares."""

from __future__ import annotations

import textwrap

import pytest

from flair_rec.errors import BundleError, ConfigError
from flair_rec.registry import AGENT_CLASSES, agent_info, register_agent

TOY = '''
"""A toy agent: one value per item, the running mean of its rewards."""

from __future__ import annotations

import numpy as np
import torch

from flair_rec.agents.base import AgentBase
from flair_rec.agents.retrieval_core import slate_decision
from flair_rec.spec import EPSILON_OPTIONS
from flair_rec.utils import linear_schedule


class ToyAgent(AgentBase):
    """Greedy slates of the items of highest mean reward."""

    name = "toy"
    ENVS = ("discrete",)
    EXPORTS = False
    NOT_EXPORTED_BECAUSE = "it has no actor"
    OPTIONS = ("k", *EPSILON_OPTIONS)
    PARTS = ("values", "counts")
    query_shape = None

    def __init__(self, *, spec, config, seed=0):
        self.spec, self.config = spec, config
        self.rng = np.random.default_rng(seed)
        self.updates = 0
        self.values = torch.zeros(spec.num_items)
        self.counts = torch.zeros(spec.num_items)

    def act(self, obs, *, explore, step):
        c = self.config
        epsilon = (linear_schedule(c.epsilon_start, c.epsilon_end, c.epsilon_decay, step)
                   if explore else 0.0)
        top = torch.topk(self.values, c.k)
        ids = np.tile(top.indices.numpy().astype(np.int64), (len(obs), 1))
        scores = np.tile(top.values.numpy().astype(np.float32), (len(obs), 1))
        return slate_decision(ids, scores, spec=self.spec, epsilon=epsilon, pool="catalog",
                              rng=self.rng)

    def update(self, batch):
        items = batch.actions[:, 0]
        self.counts.index_add_(0, items, torch.ones(len(items)))
        sums = torch.zeros_like(self.values).index_add_(0, items, batch.rewards)
        seen = self.counts > 0
        self.values[seen] += (sums[seen] - self.values[seen] * torch.bincount(
            items, minlength=len(self.values))[seen]) / self.counts[seen]
        self.updates += 1
        return {"losses/toy": float(self.values.mean())}
'''

SETTINGS = ["env.num_items=60", "env.dim=4", "env.slate_size=2", "num_envs=4",
            "warmup_steps=32", "eval_every=64", "eval_episodes=4", "eval_envs=4",
            "reference_episodes=4", "checkpoint_every=64", "buffer_size=500",
            "agent.batch_size=16", "agent.k=4", "rows_per_part=100"]


@pytest.fixture
def toy(tmp_path, monkeypatch):
    """The toy agent's file, and its one registry line."""
    (tmp_path / "toy_agent.py").write_text(textwrap.dedent(TOY))
    monkeypatch.syspath_prepend(str(tmp_path))
    register_agent("toy", "toy_agent:ToyAgent")  # the one line of AGENT_CLASSES
    yield "toy"
    del AGENT_CLASSES["toy"]
    agent_info.cache_clear()


def test_the_registry_reads_what_the_toy_agent_declares(toy):
    info = agent_info(toy)
    assert info.envs == ("discrete",) and not info.exports and not info.trains_from_logs
    assert info.options == ("k", "epsilon_start", "epsilon_end", "epsilon_decay")
    assert info.description == "Greedy slates of the items of highest mean reward."


def test_the_cli_lists_and_shows_the_toy_agent(toy, capsys):
    from flair_rec.cli.main import main

    for args in (["agents", "list"], ["agents", "show", toy]):
        try:
            main(args)
        except SystemExit as exc:
            assert not exc.code
    out = capsys.readouterr().out
    assert out.splitlines()[len(AGENT_CLASSES) - 1].split() == [  # the list's last line
        "toy", "Greedy", "slates", "of", "the", "items", "of", "highest", "mean", "reward."]
    assert "runs on: discrete envs; exports a bundle: no; trains from logs: no" in out
    assert "  epsilon_decay" in out and "  actor_lr" not in out


def test_the_toy_agent_trains_resumes_and_is_refused_by_export(toy, tmp_path):
    from flair_rec.config import resolve_config
    from flair_rec.export import export_bundle
    from flair_rec.training import Trainer, train

    with pytest.raises(ConfigError, match="agent toy has no option actor_lr"):
        resolve_config("recsim", agent=toy, sets=[*SETTINGS, "agent.actor_lr=0.1"])
    with pytest.raises(ConfigError, match="^agent toy: needs a discrete env"):
        train(resolve_config("reacher", agent=toy, steps=8), tmp_path / "reacher")
    config = resolve_config("recsim", agent=toy, sets=SETTINGS, steps=128, seed=1)
    whole = train(config, tmp_path / "whole")
    assert whole["finished"] and whole["updates"] > 0 and len(whole["eval_history"]) == 2
    trainer = Trainer(config, tmp_path / "resumed")
    try:
        trainer.run(stop_after_vector_steps=16)  # the checkpoint at 64 steps
    finally:
        trainer.close()
    resumed = train(config, tmp_path / "resumed", resume=True)
    assert resumed["eval_history"] == whole["eval_history"]
    with pytest.raises(BundleError, match="agent toy has no retrieval actor .it has no actor."):
        export_bundle(tmp_path / "whole", tmp_path / "bundle")
