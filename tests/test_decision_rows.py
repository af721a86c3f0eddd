"""One decision-row builder (``flair_rec.logs.decision_rows``): its rules (positions -> ids
and keys, padding, rows, broadcasting)."""

from __future__ import annotations

import numpy as np
import pytest

from flair_rec.item_keys import KeyMap
from flair_rec.logs import decision_batch, decision_rows

NUM_ITEMS = 12
ITEM_IDS = 1000 + 7 * np.arange(NUM_ITEMS, dtype=np.int64)
KEYS = KeyMap(np.asarray([f"sku-{i}" for i in ITEM_IDS], dtype=object))


def test_builder_rules_padding_rows_and_scalars():
    positions = np.array([[3, -1], [0, 1], [2, -1]])
    columns = decision_rows(
        rows=np.array([0, 2]), state=np.zeros((3, 2, 2)), run_id="r", policy_version="p",
        index_version="i", episode_id=np.array([5, 6, 7]), step=np.array([0, 1, 2]),
        env_index=np.arange(3), timestamp=1.5, epsilon=0.25, slate=positions[:, :1],
        candidates=positions, candidate_scores=np.array([[1.0, -np.inf]] * 3),
        item_ids=ITEM_IDS, item_keys=KEYS)
    assert columns["state"].shape == (2, 4) and columns["state"].dtype == np.float32
    assert columns["candidate_ids"].tolist() == [[ITEM_IDS[3], -1], [ITEM_IDS[2], -1]]
    assert columns["candidate_keys"].to_pylist() == [[f"sku-{ITEM_IDS[3]}", None],
                                                     [f"sku-{ITEM_IDS[2]}", None]]
    assert columns["slate_ids"].tolist() == [[ITEM_IDS[3]], [ITEM_IDS[2]]]
    assert columns["episode_id"].tolist() == [5, 7] and columns["step"].dtype == np.int32
    assert columns["epsilon"].tolist() == [0.25, 0.25] and columns["query_noise"].tolist() == [0, 0]
    assert "clicks" not in columns and "request_id" not in columns  # null when not given
    batch = decision_batch(columns)
    assert batch.num_rows == 2 and batch.column("timestamp").null_count == 0
    assert batch.column("candidate_scores").to_pylist() == [[1.0, -np.inf]] * 2
    with pytest.raises(ValueError, match="keys come from item_keys"):
        decision_rows(state=np.zeros((1, 1)), run_id="r", policy_version="p",
                      index_version="i", episode_id=0, step=0, env_index=0, timestamp=0.0,
                      epsilon=0.0, slate=[[0]], item_ids=ITEM_IDS, slate_keys=[["x"]])
