"""``flair-rec export`` on real (tiny, briefly trained) runs of every exportable agent."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
from support.cli import Ran, run_cli  # noqa: E402
from support.settings import EXPORT_TINY  # noqa: E402

from flair_rec.config import agent_sets, resolve_config  # noqa: E402
from flair_rec.errors import BundleError, CheckpointError  # noqa: E402
from flair_rec.export import export_bundle  # noqa: E402
from flair_rec.registry import agent_info, agent_names  # noqa: E402
from flair_rec.serving import Recommender, load_bundle  # noqa: E402
from flair_rec.threads import onnx_session_options  # noqa: E402
from flair_rec.training import load_run, train  # noqa: E402

# the agents that declare they export and run on an item catalog
EXPORTABLE = [name for name in agent_names()
              if agent_info(name).exports and "discrete" in agent_info(name).envs]
ONE_QUERY = ("ddpg-knn", "ddpg2-knn", "sac-knn")  # one query, its k nearest items


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    for agent in [*EXPORTABLE, "dqn-oracle"]:
        config = resolve_config("recsim", agent=agent, sets=agent_sets(agent, EXPORT_TINY),
                                steps=200, seed=0)
        train(config, root / agent)
        out[agent] = root / agent
    return out


def _cli(*argv: str) -> Ran:
    """``flair-rec ARGV`` in this process (no child pays torch's start-up)."""
    return run_cli(*argv)


@pytest.mark.parametrize("agent", EXPORTABLE)
def test_export_parity_and_agreement(runs, agent, tmp_path):
    bundle = export_bundle(runs[agent], tmp_path / "bundle")
    manifest = load_bundle(bundle).manifest
    loaded = load_run(runs[agent])
    assert manifest.agent == agent and manifest.k == 4 and manifest.num_items == 200
    assert manifest.dim == 8 and manifest.state_dim == loaded.spec.state_dim
    assert manifest.opset >= 17 and manifest.catalog_sha256 == loaded.catalog_info["sha256"]
    assert (manifest.num_queries, manifest.neighbours_per_query) == (
        (1, 4) if agent in ONE_QUERY else (4, 1))
    assert manifest.policy_version and manifest.index_version and manifest.exported_at
    for name in ("actor.onnx", "selection.onnx"):
        onnx.checker.check_model(str(bundle / name), full_check=True)
        graph = onnx.load(str(bundle / name)).graph
        assert graph.input[0].type.tensor_type.shape.dim[0].dim_param  # dynamic batch axis

    # The trained weights moved away from the init (the run really updated).
    fresh = type(loaded.agent)(spec=loaded.spec, config=loaded.agent.config, seed=0)
    moved = [not torch.equal(a, b) for a, b in zip(
        loaded.agent.retrieval_module().state_dict().values(),
        fresh.retrieval_module().state_dict().values(), strict=True)]
    assert any(moved)

    # onnxruntime vs torch on 1000 random states, batch 1 and batch 256.
    retrieval = loaded.agent.retrieval_module().eval()
    selection = loaded.agent.selection_module().eval()
    options = onnx_session_options(1)
    actor = ort.InferenceSession(str(bundle / "actor.onnx"), options,
                                 providers=["CPUExecutionProvider"])
    scorer = ort.InferenceSession(str(bundle / "selection.onnx"), options,
                                  providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    states = rng.standard_normal((1000, manifest.state_dim)).astype(np.float32)
    reps = np.load(bundle / "representations.npy")
    items = reps[rng.integers(0, 200, (1000, 4))]
    worst = 0.0
    with torch.no_grad():
        want_q = retrieval(torch.from_numpy(states)).numpy()
        want_s = selection(torch.from_numpy(states), torch.from_numpy(items)).numpy()
    for i in range(1000):
        got = actor.run(None, {"state": states[i: i + 1]})[0]
        worst = max(worst, float(np.abs(got - want_q[i: i + 1]).max()))
        got = scorer.run(None, {"state": states[i: i + 1], "items": items[i: i + 1]})[0]
        worst = max(worst, float(np.abs(got - want_s[i: i + 1]).max()))
    for lo in range(0, 1000, 256):
        hi = min(lo + 256, 1000)
        got = actor.run(None, {"state": states[lo:hi]})[0]
        worst = max(worst, float(np.abs(got - want_q[lo:hi]).max()))
        got = scorer.run(None, {"state": states[lo:hi], "items": items[lo:hi]})[0]
        worst = max(worst, float(np.abs(got - want_s[lo:hi]).max()))
    assert worst <= 1e-5
    # Dynamic n: selection over a different number of items than at export.
    got = scorer.run(None, {"state": states[:3], "items": reps[None, :7].repeat(3, 0)})[0]
    assert got.shape == (3, 7)

    # The Recommender's greedy slate is the agent's own greedy action (ε = 0, m = 1).
    recommender = Recommender(bundle)
    obs = rng.standard_normal((300, manifest.state_dim)).astype(np.float32)
    decision = loaded.agent.act(obs, explore=False)
    out = recommender.recommend(obs, m=1)
    item_ids = loaded.item_ids[decision.actions[:, 0]]
    assert (out.item_ids[:, 0] == item_ids).mean() >= 0.99  # float ties aside
    # One candidate rule: the run and its bundle list the same candidates, column by column.
    agent_candidates = loaded.item_ids[decision.candidate_ids]
    assert (agent_candidates == out.candidate_ids).all(axis=1).mean() >= 0.99


def test_export_cli_and_errors(runs, tmp_path):
    done = _cli("export", str(runs["flair"]), "--out", str(tmp_path / "b"))
    assert done.returncode == 0, done.stderr
    assert "onnxruntime vs torch" in done.stdout
    # A second export to the same place is refused, overwrite replaces it atomically.
    with pytest.raises(BundleError, match="already exists"):
        export_bundle(runs["flair"], tmp_path / "b")
    export_bundle(runs["flair"], tmp_path / "b", overwrite=True)
    # no temp dirs left; the writer lock file of the bundle stays beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == [".b.lock", "b"]

    done = _cli("export", str(runs["dqn-oracle"]), "--out", str(tmp_path / "oracle"))
    assert done.returncode == 1
    assert done.stderr.startswith("error: ") and "no retrieval actor" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "oracle").exists()

    empty = tmp_path / "untrained"
    empty.mkdir()
    (empty / "config.toml").write_text((runs["flair"] / "config.toml").read_text())
    with pytest.raises(CheckpointError, match="no checkpoint.pt") as info:
        export_bundle(empty, tmp_path / "x")
    assert "\n" not in str(info.value)
    with pytest.raises(CheckpointError, match="not found"):
        export_bundle(tmp_path / "missing", tmp_path / "y")


def test_export_refuses_mismatched_representations(runs, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(runs["ddpg-knn"], run)
    reps = np.load(run / "representations.npy")
    np.save(run / "representations.npy", reps[::-1].copy())
    with pytest.raises(BundleError, match="does not match"):
        export_bundle(run, tmp_path / "b")
    np.save(run / "representations.npy", reps)
    info = json.loads((run / "catalog.json").read_text())
    (run / "catalog.json").write_text(json.dumps(dict(info, sha256="0" * 64)))
    with pytest.raises(BundleError, match="sha256"):
        export_bundle(run, tmp_path / "b")
    assert not (tmp_path / "b").exists()


def test_export_refuses_a_checkpoint_with_non_finite_weights(runs, tmp_path):
    """A diverged run (all-NaN weights) passed the parity check (NaN on both sides) and
    served null scores; now export refuses it in one line."""
    import shutil

    from flair_rec.checkpoints import save_checkpoint
    from flair_rec.training.run_folder import read_run_checkpoint

    run = tmp_path / "run"
    shutil.copytree(runs["flair"], run)
    state = read_run_checkpoint(run / "checkpoint.pt")

    def poison(value):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            return torch.full_like(value, float("nan"))
        if isinstance(value, dict):
            return {key: poison(item) for key, item in value.items()}
        return value

    state["agent"] = poison(state["agent"])
    save_checkpoint(run / "checkpoint.pt", state)
    done = _cli("export", str(run), "--out", str(tmp_path / "b"))
    assert done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert "non-finite value(s)" in done.stderr and "refusing to export it" in done.stderr
    assert not (tmp_path / "b").exists()


def test_an_empty_npy_part_of_the_run_is_named(runs, tmp_path):
    """An empty item_ids.npy printed only "aborted" (click turns numpy's EOFError into an
    Abort), even with --debug."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(runs["flair"], run)
    (run / "item_ids.npy").write_bytes(b"")
    done = _cli("export", str(run), "--out", str(tmp_path / "b"))
    assert done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert f"{run / 'item_ids.npy'}: cannot be read as a .npy array" in done.stderr


@pytest.mark.parametrize("text, fragment", [
    ("[" * 100_000 + "]" * 100_000, "cannot be read as JSON (nested too deeply)"),
    ('{"num_items": ' + "9" * 5000 + "}", "cannot be read as JSON (Exceeds the limit"),
    ('{"sha256": "x", "num_items": ' + "9" * 4000 + ', "dim": 8, "normalizer": {}}',
     "field 'num_items' must be a positive integer up to 1099511627776"),
])
def test_a_hostile_catalog_json_is_one_line(runs, tmp_path, text, fragment):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(runs["flair"], run)
    (run / "catalog.json").write_text(text)
    done = _cli("export", str(run), "--out", str(tmp_path / "b"))
    assert done.returncode == 1 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert f"{run / 'catalog.json'}: " in done.stderr and fragment in done.stderr
