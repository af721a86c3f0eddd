"""Shared pytest set-up: deliberate thread counts so torch, faiss and
onnxruntime do not oversubscribe the 2-core machine."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flair_rec.threads import configure_threads  # noqa: E402

configure_threads(torch_threads=1, faiss_threads=1)


from dataclasses import dataclass  # noqa: E402

import pytest  # noqa: E402

# The modules whose learning runs and grids take 10-50 s a test: collected first, so that
# `make test`'s two workers take them at the start and finish on the short tests together
# (in file order they came last, and one worker ran the last of them while the other idled).
LONG_MODULES = ("test_learning.py", "test_savo.py", "test_more_agents.py",
                "test_continuous_agents.py", "test_pipelines.py", "test_ope_ray.py")


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.path.name not in LONG_MODULES)  # stable: file order kept


@dataclass
class CliResult:
    exit_code: int
    output: str  # stdout and stderr together


@pytest.fixture
def cli():
    """Run ``flair-rec ARGS`` in this process as the console script does
    (``support.cli.run_cli``); returns the exit code and everything it printed."""
    from support.cli import run_cli

    def run(*args) -> CliResult:
        ran = run_cli(*args)
        return CliResult(ran.returncode, ran.stdout + ran.stderr)

    return run


# ------------------------------------------------------------------ shared fixtures
# (the helpers behind them are plain functions in tests/support/, for tests that need
# other arguments or another scope)


@pytest.fixture
def tiny_bundle(tmp_path):
    """A fresh real bundle from tiny torch modules (``support.bundles.make_tiny_bundle``):
    ``(path, actor, selection, item_ids, representations)``."""
    pytest.importorskip("torch")
    from support.bundles import make_tiny_bundle

    return make_tiny_bundle(tmp_path / "bundle")


@pytest.fixture
def port() -> int:
    """A free TCP port on 127.0.0.1."""
    from support.server import free_port

    return free_port()


@pytest.fixture
def tiny_settings() -> list[str]:
    """The ``--set`` overrides of a tiny RecSim training run (a few seconds)."""
    from support.settings import TINY

    return list(TINY)


@pytest.fixture(scope="module", params=[1, 3])
def logged(request, tmp_path_factory):
    """A bundle that retrieves and ranks by affinity over the RecSim world ``SIM``, and a
    decision log collected from it with epsilon 0.4 (slate size 1 and 3)."""
    pytest.importorskip("torch")
    import numpy as np
    from support.bundles import AffinitySelection, InterestActor
    from support.settings import SIM

    from flair_rec.envs.recsim import RecSimVectorEnv
    from flair_rec.evaluation.collect import CollectConfig, collect
    from flair_rec.evaluation.targets import BundleTarget
    from flair_rec.export import write_bundle

    m = request.param
    root = tmp_path_factory.mktemp(f"obp-m{m}")
    env = RecSimVectorEnv(num_envs=1, **SIM)
    bundle = write_bundle(root / "bundle", retrieval=InterestActor(SIM["dim"], 6),
                          selection=AffinitySelection(), state_dim=SIM["dim"],
                          item_ids=np.asarray(env.item_ids),
                          representations=np.asarray(env.action_representations),
                          agent="tiny", k=6, m=m, index_kind="flat", run_id="obp")
    config = CollectConfig(episodes=40, epsilon=0.4, m=m, freeze_interests=True, seed=2,
                           env_kwargs=SIM)
    collect(BundleTarget(bundle), root / "log", config)
    return {"root": root, "bundle": bundle, "m": m}
