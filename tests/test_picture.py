"""``flair-rec experiment picture`` and ``flair_rec.picture`` on tiny trained runs, and the
``keep_checkpoints`` setting that keeps a run's earlier checkpoints for it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from flair_rec.config import agent_sets, resolve_config  # noqa: E402
from flair_rec.errors import CheckpointError  # noqa: E402
from flair_rec.picture import Projection, draw, snapshot  # noqa: E402
from flair_rec.training import load_run, make_envs, train  # noqa: E402

# A tiny RecSim: 300 items, D = 8, 4 envs; 2 000 steps take a few seconds.
TINY = [
    "env.num_items=300", "env.dim=8", "num_envs=4", "warmup_steps=64", "eval_every=1000",
    "eval_episodes=4", "eval_envs=4", "reference_episodes=4", "checkpoint_every=1000",
    "buffer_size=5000", "agent.batch_size=32", "agent.actor_hidden=[32, 32]",
    "agent.critic_hidden=[32]", "agent.encoder_dim=16", "log_decisions=false",
]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("picture-runs")
    train(resolve_config("recsim", agent="flair", sets=[*TINY, "keep_checkpoints=true"],
                         steps=2000, seed=0), root / "flair")
    train(resolve_config("recsim", agent="ddpg-knn", sets=agent_sets("ddpg-knn", TINY),
                         steps=1000, seed=0),
          root / "ddpg-knn")
    train(resolve_config("reacher", agent="flair", steps=100, seed=0, sets=[
        "num_envs=2", "warmup_steps=50", "eval_every=0", "eval_episodes=1", "eval_envs=1",
        "reference_episodes=1", "checkpoint_every=0", "buffer_size=500",
        "agent.batch_size=16", "agent.actor_hidden=[16]", "agent.critic_hidden=[16]",
        "log_decisions=false"]), root / "reacher")
    return {"flair": root / "flair", "ddpg-knn": root / "ddpg-knn", "reacher": root / "reacher"}


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    from flair_rec.cli.main import main

    code = 0
    try:
        main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# ----------------------------------------------------------------------------- keep_checkpoints

def test_keep_checkpoints_keeps_every_checkpoint(runs: dict[str, Path]) -> None:
    flair = runs["flair"]
    kept = sorted(path.name for path in flair.glob("checkpoint-*.pt"))
    assert kept == ["checkpoint-1000.pt", "checkpoint-2000.pt"]
    assert (flair / "checkpoint-2000.pt").read_bytes() == (flair / "checkpoint.pt").read_bytes()
    assert not list(flair.glob(".*.tmp"))
    early = load_run(flair, flair / "checkpoint-1000.pt")
    assert early.global_step == 1000 and load_run(flair).global_step == 2000
    # off by default
    assert not list(runs["ddpg-knn"].glob("checkpoint-*.pt"))
    with pytest.raises(CheckpointError, match="checkpoint-7.pt: checkpoint file not found"):
        load_run(flair, flair / "checkpoint-7.pt")


# ----------------------------------------------------------------------------- the data

@pytest.mark.parametrize("agent", ["flair", "ddpg-knn"])
def test_snapshot_is_the_agents_exact_retrieval(runs: dict[str, Path], agent: str) -> None:
    snap = snapshot(runs[agent], seed=3)
    reps = snap.representations
    n, d = reps.shape
    assert (n, d) == (300, 8) and snap.values.shape == (300,)
    k = 4
    assert snap.candidates.shape == (k,) and snap.scores.shape == (k,)
    assert snap.slate.shape == (1,) and snap.best.shape == (10,)
    distances = ((snap.queries[:, None, :].astype(np.float64) - reps[None]) ** 2).sum(-1)
    if agent == "flair":
        assert snap.queries.shape == (k, d)
        # each query's candidate is its nearest item (tie-tolerant brute force)
        got = distances[np.arange(k), snap.candidates]
        np.testing.assert_allclose(got, distances.min(axis=1), rtol=1e-5, atol=1e-6)
    else:
        assert snap.queries.shape == (1, d) and snap.neighbours_per_query == k
        # the one query's k nearest items
        np.testing.assert_allclose(np.sort(distances[0, snap.candidates]),
                                   np.sort(distances[0])[:k], rtol=1e-5, atol=1e-6)
    # the pick is the selection Q's arg-max among the candidates
    assert snap.slate[0] == snap.candidates[np.argmax(snap.scores)]
    # the top 10: an arg-sort of the env's exact expected reward over all items
    env = make_envs(load_run(runs[agent]).config, 1, 3)
    obs, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs[0], snap.state)
    expected = env.unwrapped.expected_reward(np.repeat(snap.state[None], n, axis=0),
                                             np.arange(n)[:, None])
    env.close()
    np.testing.assert_allclose(snap.values, expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(expected[snap.best], np.sort(expected)[::-1][:10], rtol=1e-6)
    assert snap.best[0] == np.argmax(expected)
    facts = snap.facts()
    assert facts["picked_rank"] >= 1 and 0 < facts["picked_ratio"] <= 1


def test_the_state_is_seeded_and_shared_by_runs_of_one_env(runs: dict[str, Path]) -> None:
    a, b = snapshot(runs["flair"], seed=5), snapshot(runs["ddpg-knn"], seed=5)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.best, b.best)
    assert not np.array_equal(a.state, snapshot(runs["flair"], seed=6).state)
    again = snapshot(runs["flair"], seed=5)
    np.testing.assert_array_equal(again.queries, a.queries)
    np.testing.assert_array_equal(again.candidates, a.candidates)


def test_projection_is_the_pca_of_the_catalog() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 5)) * np.array([5.0, 2.0, 1.0, 0.5, 0.1])
    proj = Projection.fit(x)
    np.testing.assert_allclose(proj.components @ proj.components.T, np.eye(2), atol=1e-10)
    points = proj(x)
    assert points.shape == (200, 2)
    np.testing.assert_allclose(points.mean(axis=0), 0.0, atol=1e-10)
    cov = np.cov(x, rowvar=False)
    top = np.sort(np.linalg.eigvalsh(cov))[::-1][:2]
    np.testing.assert_allclose(points.var(axis=0, ddof=1), top, rtol=1e-8)
    assert proj.explained[0] > proj.explained[1] > 0
    np.testing.assert_array_equal(Projection.fit(x).components, proj.components)  # deterministic
    one = Projection.fit(x[:, :1])  # D = 1: the second coordinate is 0
    assert one(x[:, :1]).shape == (200, 2) and np.all(one(x[:, :1])[:, 1] == 0)


def test_draw_writes_a_png(runs: dict[str, Path], tmp_path: Path) -> None:
    snaps = [snapshot(runs["flair"]), snapshot(runs["ddpg-knn"])]
    out = draw(snaps, tmp_path / "sub" / "p.png", title="t")
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert sorted(p.name for p in out.parent.iterdir()) == ["p.png"]  # no temporary left


# ----------------------------------------------------------------------------- the command

def test_command_writes_the_picture(runs: dict[str, Path], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    import matplotlib.image

    out = tmp_path / "picture.png"
    code, stdout, err = _cli(["experiment", "picture", str(runs["flair"] / "checkpoint-1000.pt"),
                              str(runs["flair"]), str(runs["ddpg-knn"]), "--out", str(out),
                              "--seed", "2", "--label", "early", "--label", "late",
                              "--label", "knn"], capsys)
    assert code == 0, err
    lines = stdout.strip().splitlines()
    assert len(lines) == 4 and lines[-1] == f"wrote {out}"
    assert "FLAIR @ 1,000 steps" in lines[0] and "DDPG k-NN @ 1,000 steps" in lines[2]
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    image = matplotlib.image.imread(out)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200


@pytest.mark.parametrize("case", ["missing", "empty-folder", "reacher", "labels",
                                  "missing-checkpoint"])
def test_bad_input_is_one_line_and_non_zero(runs: dict[str, Path], tmp_path: Path, case: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    source = {"missing": tmp_path / "nope", "empty-folder": tmp_path,
              "reacher": runs["reacher"], "labels": runs["flair"],
              "missing-checkpoint": runs["flair"] / "checkpoint-3.pt"}[case]
    out = tmp_path / "x.png"
    extra = ["--label", "a", "--label", "b"] if case == "labels" else []
    code, _, err = _cli(["experiment", "picture", str(source), "--out", str(out), *extra],
                        capsys)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and not out.exists()
    fragment = {"missing": f"{source}: no such run folder or checkpoint file",
                "empty-folder": f"{source}: not a run folder",
                "reacher": f"{source}: a run of FlairRec/Reacher-v0 has no item catalog",
                "labels": "--label given 2 times for 1 sources",
                "missing-checkpoint": f"{source}: no such run folder or checkpoint file"}[case]
    assert fragment in lines[0]
