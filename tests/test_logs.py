"""Parquet decision log / episode log: round trips, rollover, crash safety, OBP format."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from support.cli import run_cli

from flair_rec.errors import LogError
from flair_rec.logs import (
    DECISION_SCHEMA,
    EPISODE_SCHEMA,
    DecisionLogWriter,
    EpisodeLog,
    iter_decision_batches,
    list_parts,
    open_decisions,
    prune_parts,
    to_obp_long,
)


def _columns(rows: int, start: int = 0, m: int = 2, k: int = 3, state_dim: int = 4) -> dict:
    rng = np.random.default_rng(start)
    episode = np.arange(start, start + rows, dtype=np.int64)
    return {
        "run_id": "run-1",
        "policy_version": "p7",
        "episode_id": episode,
        "step": (episode % 20).astype(np.int32),
        "env_index": np.zeros(rows, dtype=np.int64),  # cast to int32 on write
        "timestamp": 1_700_000_000.25 + episode,  # seconds since the epoch
        "state": rng.normal(size=(rows, state_dim)).astype(np.float32),
        "candidate_ids": rng.integers(0, 100, size=(rows, k)),
        "candidate_scores": rng.normal(size=(rows, k)),
        "slate_ids": rng.integers(0, 100, size=(rows, m)),
        "slate_pscore": rng.random(rows),
        "pscore_item_position": rng.random((rows, m)),
        "clicks": rng.integers(0, 2, size=(rows, m)).astype(np.int8),
        "reward": rng.random(rows),
        "terminated": episode % 2 == 0,
        "truncated": False,
        "epsilon": 0.1,
        "query_noise": np.zeros(rows, dtype=np.float32),
    }


def test_round_trip_every_column_type(tmp_path: Path) -> None:
    cols = _columns(6)
    with DecisionLogWriter(tmp_path / "log") as writer:
        writer.write(cols)
    assert writer.parts == ["part-00000.parquet"]
    table = open_decisions(tmp_path / "log").to_table()
    assert table.schema == DECISION_SCHEMA
    assert table.num_rows == 6
    assert table.column("run_id").to_pylist() == ["run-1"] * 6
    assert table.column("policy_version").to_pylist() == ["p7"] * 6
    np.testing.assert_array_equal(table.column("episode_id").to_numpy(), cols["episode_id"])
    np.testing.assert_array_equal(table.column("step").to_numpy(), cols["step"])
    assert table.column("env_index").to_pylist() == [0] * 6
    first = table.column("timestamp")[0].as_py()
    assert first == dt.datetime(2023, 11, 14, 22, 13, 20, 250000)
    list_dtypes = {
        "state": np.float32,
        "candidate_ids": np.int64,
        "candidate_scores": np.float32,
        "slate_ids": np.int64,
        "pscore_item_position": np.float64,
        "clicks": np.int8,
    }
    for name, dtype in list_dtypes.items():
        got = np.array(table.column(name).to_pylist(), dtype=dtype)
        np.testing.assert_array_equal(got, np.asarray(cols[name]).astype(dtype), err_msg=name)
    np.testing.assert_array_equal(table.column("slate_pscore").to_numpy(), cols["slate_pscore"])
    np.testing.assert_array_equal(table.column("reward").to_numpy(), cols["reward"])
    assert table.column("terminated").to_pylist() == [True, False] * 3
    assert table.column("truncated").to_pylist() == [False] * 6
    np.testing.assert_allclose(table.column("epsilon").to_numpy(), 0.1, rtol=1e-6)


def test_missing_columns_are_null_and_ragged_lists(tmp_path: Path) -> None:
    with DecisionLogWriter(tmp_path) as writer:
        writer.write(
            {
                "episode_id": np.array([1, 2, 3]),
                "slate_ids": [np.array([4, 5]), [6], None],  # ragged, one null
                "query_noise": np.float32(0.3),
                "timestamp": np.array(["2024-01-01T00:00:00"], dtype="datetime64[s]").repeat(3),
            }
        )
    table = open_decisions(tmp_path).to_table()
    assert table.column("slate_ids").to_pylist() == [[4, 5], [6], None]
    for name in (
        "run_id",
        "state",
        "slate_pscore",
        "pscore_item_position",
        "clicks",
        "reward",
        "terminated",
        "epsilon",
    ):
        assert table.column(name).null_count == 3, name
    np.testing.assert_allclose(table.column("query_noise").to_numpy(), 0.3, rtol=1e-6)
    assert table.column("timestamp")[2].as_py() == dt.datetime(2024, 1, 1)


def test_part_rollover_and_row_groups(tmp_path: Path) -> None:
    writer = DecisionLogWriter(tmp_path, rows_per_part=10, row_group_size=4)
    for start in range(0, 25, 7):
        writer.write(_columns(min(7, 25 - start), start=start))
    assert writer.parts == ["part-00000.parquet", "part-00001.parquet"]
    assert writer.rows_pending == 5
    assert list_parts(tmp_path) == writer.parts  # open part is not visible
    writer.close()
    assert list_parts(tmp_path) == [
        "part-00000.parquet",
        "part-00001.parquet",
        "part-00002.parquet",
    ]
    sizes = [pq.ParquetFile(tmp_path / p).metadata for p in writer.parts]
    assert [meta.num_rows for meta in sizes] == [10, 10, 5]
    groups = [
        meta.row_group(i).num_rows for i in range(sizes[0].num_row_groups) for meta in sizes[:1]
    ]
    assert groups == [4, 4, 2]
    episodes = open_decisions(tmp_path).to_table().column("episode_id").to_pylist()
    assert episodes == list(range(25))
    assert not [name for name in os.listdir(tmp_path) if name.endswith(".tmp")]


def test_shared_writers_claim_distinct_parts(tmp_path: Path) -> None:
    # Two writers on one folder (the server's worker processes), parts opened and closed
    # interleaved: no part is overwritten, every row is readable once.
    first = DecisionLogWriter(tmp_path, rows_per_part=5, row_group_size=5, shared=True)
    second = DecisionLogWriter(tmp_path, rows_per_part=5, row_group_size=5, shared=True)
    first.write(_columns(3, start=0))  # row group not flushed yet: no part claimed
    second.write(_columns(5, start=100))  # claims part 0, closes it
    first.write(_columns(4, start=3))  # claims part 1 (0 is taken), closes it, opens 2
    second.write(_columns(2, start=105))  # claims part 3 (2 is open in `first`)
    first.close()
    second.close()
    assert sorted(first.written_parts + second.written_parts) == list_parts(tmp_path)
    assert len(list_parts(tmp_path)) == 4
    ids = sorted(open_decisions(tmp_path).to_table().column("episode_id").to_pylist())
    assert ids == [*range(7), *range(100, 107)]
    assert not [name for name in os.listdir(tmp_path) if name.endswith(".tmp")]


def test_close_part_for_checkpoints_and_resume_continues(tmp_path: Path) -> None:
    writer = DecisionLogWriter(tmp_path, rows_per_part=100, row_group_size=50)
    assert writer.close_part() is None  # nothing written yet
    writer.write(_columns(3))
    assert writer.close_part() == "part-00000.parquet"
    writer.write(_columns(2, start=3))
    writer.close()
    resumed = DecisionLogWriter(tmp_path)
    resumed.write(_columns(1, start=5))
    resumed.close()
    assert resumed.written_parts == ["part-00002.parquet"]
    # parts = the whole log (what a checkpoint keeps), earlier parts included
    assert resumed.parts == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    assert open_decisions(tmp_path).count_rows() == 6
    with pytest.raises(LogError, match="part-00001.parquet: part already exists"):
        with DecisionLogWriter(tmp_path, start_part=1) as clash:
            clash.write(_columns(1))


CRASHING_WRITER = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from flair_rec.logs import DecisionLogWriter
    writer = DecisionLogWriter(sys.argv[1], rows_per_part=8, row_group_size=3)
    for start in range(0, 20, 5):   # 20 rows: parts 0 and 1 closed, 4 rows in the open part
        writer.write({"episode_id": np.arange(start, start + 5), "reward": np.ones(5)})
    print(writer.parts, writer.rows_pending, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_killed_writer_leaves_only_readable_visible_parts(tmp_path: Path) -> None:
    log = tmp_path / "log"
    result = subprocess.run(
        [sys.executable, "-c", CRASHING_WRITER, str(log)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert result.stdout.strip() == "['part-00000.parquet', 'part-00001.parquet'] 4"
    assert list_parts(log) == ["part-00000.parquet", "part-00001.parquet"]
    assert (log / ".part-00002.parquet.tmp").exists()  # the abandoned part, hidden
    # the writer never finished: readers refuse the folder (its parts are whole, though)
    with pytest.raises(LogError, match="incomplete decision log: .* did not finish it"):
        open_decisions(log)
    table = open_decisions(log, allow_incomplete=True).to_table()
    assert table.column("episode_id").to_pylist() == list(range(16))
    # resume from a checkpoint that knew only part 0: later parts and temps go
    prune_parts(log, keep=["part-00000.parquet"])
    assert sorted(os.listdir(log)) == ["_log.json", "part-00000.parquet"]
    with DecisionLogWriter(log) as writer:
        writer.write({"episode_id": np.array([99])})
    assert writer.written_parts == ["part-00001.parquet"]
    assert writer.parts == ["part-00000.parquet", "part-00001.parquet"]
    assert open_decisions(log).count_rows() == 9
    # an explicit start_part (the checkpoint's part count) gives the same view
    prune_parts(log, keep=["part-00000.parquet"])
    with DecisionLogWriter(log, start_part=1) as again:
        again.write({"episode_id": np.array([7])})
    assert again.parts == ["part-00000.parquet", "part-00001.parquet"]


def test_a_finished_log_lists_its_parts_and_readers_hold_it_to_them(tmp_path: Path) -> None:
    import json
    import shutil

    log = tmp_path / "log"
    with DecisionLogWriter(log, rows_per_part=6) as writer:
        writer.write(_columns(4))
        assert not (log / "_log.json").exists()  # nothing on disk yet: rows are buffered
        writer.write(_columns(10, start=4))  # the first part is written and closed
        assert json.loads((log / "_log.json").read_text())["state"] == "writing"
    state = json.loads((log / "_log.json").read_text())
    assert state["state"] == "complete" and state["finished_at"]
    assert state["parts"] == {"part-00000.parquet": 6, "part-00001.parquet": 6,
                              "part-00002.parquet": 2}
    assert open_decisions(log).count_rows() == 14
    shutil.copy(log / "part-00002.parquet", log / "part-00003.parquet")  # a copied part
    with pytest.raises(LogError, match="part part-00003.parquet is not listed in it"):
        open_decisions(log)
    (log / "part-00003.parquet").unlink()
    (log / "part-00001.parquet").unlink()
    with pytest.raises(LogError, match="part part-00001.parquet is listed in it but missing"):
        open_decisions(log)
    shutil.copy(log / "part-00000.parquet", log / "part-00001.parquet")
    shutil.copy(log / "part-00002.parquet", log / "part-00000.parquet")
    with pytest.raises(LogError, match="holds 2 rows, its log's _log.json says 6"):
        open_decisions(log)
    # an exception inside the writer's block: the rows are visible, the log is not complete
    with pytest.raises(RuntimeError), DecisionLogWriter(tmp_path / "failed") as failed:
        failed.write(_columns(3))
        raise RuntimeError("the command failed half-way")
    with pytest.raises(LogError, match="incomplete decision log: .*'writing'"):
        open_decisions(tmp_path / "failed")


def test_a_served_log_is_open_and_read_as_its_closed_parts(tmp_path: Path) -> None:
    """The server's log is never complete (its workers keep appending): a reader takes the
    parts closed so far, each of them whole; a later part is simply read next time."""
    import json

    writer = DecisionLogWriter(tmp_path, shared=True, rows_per_part=5)
    writer.write(_columns(7))  # part 0 closed, 2 rows in the open part
    assert json.loads((tmp_path / "_log.json").read_text())["state"] == "open"
    assert open_decisions(tmp_path).count_rows() == 5
    writer.close()
    assert json.loads((tmp_path / "_log.json").read_text())["state"] == "open"
    assert open_decisions(tmp_path).count_rows() == 7
    # a server restarted on the folder checks it with a plain writer: the state stays
    DecisionLogWriter(tmp_path).close()
    assert json.loads((tmp_path / "_log.json").read_text())["state"] == "open"


def test_a_part_that_is_not_a_regular_file_is_refused_not_read(tmp_path: Path) -> None:
    with DecisionLogWriter(tmp_path) as writer:
        writer.write(_columns(3))
    (tmp_path / "_log.json").unlink()  # a log of an older flair-rec: no state file
    os.mkfifo(tmp_path / "part-00001.parquet")  # reading it would block forever
    with pytest.raises(LogError, match="part-00001.parquet: not a regular file"):
        open_decisions(tmp_path)
    done = run_cli("logs", "export", "--logs", tmp_path, "--out", tmp_path.parent / "x.parquet",
                   "--format", "long")
    assert done.returncode == 1 and "not a regular file" in done.stderr


def test_iter_decision_batches_streams_selected_columns(tmp_path: Path) -> None:
    with DecisionLogWriter(tmp_path, rows_per_part=40, row_group_size=10) as writer:
        writer.write(_columns(100))
    batches = list(iter_decision_batches(tmp_path, columns=["episode_id", "reward"], batch_size=16))
    assert all(batch.num_rows <= 16 for batch in batches)
    assert all(batch.schema.names == ["episode_id", "reward"] for batch in batches)
    episodes = np.concatenate([batch.column("episode_id").to_numpy() for batch in batches])
    np.testing.assert_array_equal(episodes, np.arange(100))
    with pytest.raises(LogError, match="no column 'rewards'"):
        list(iter_decision_batches(tmp_path, columns=["rewards"]))


def test_obp_long_format_hand_computed() -> None:
    table = pa.Table.from_batches(
        [
            _to_batch(
                {
                    "slate_ids": [[10, 20], [30], [40, 50], [60, 70]],
                    "clicks": [[0, 1], None, [1, 0], None],
                    "reward": np.array([1.0, 1.0, 1.0, 0.5]),
                    "slate_pscore": pa.array([0.1, 0.3, None, 0.2], type=pa.float64()),
                    "pscore_item_position": [[0.5, 0.4], [0.3], None, [0.25, 0.5]],
                    "pscore_cascade": [[0.5, 0.1], [0.3], None, None],
                }
            )
        ]
    )
    long = to_obp_long(table)
    assert long.column_names == [
        "slate_id",
        "position",
        "action",
        "reward",
        "pscore",
        "pscore_item_position",
        "pscore_cascade",
    ]
    assert long.column("slate_id").to_pylist() == [0, 0, 1, 2, 2, 3, 3]
    assert long.column("position").to_pylist() == [0, 1, 0, 0, 1, 0, 1]
    assert long.column("action").to_pylist() == [10, 20, 30, 40, 50, 60, 70]
    # clicks per position; m = 1 without clicks -> decision reward; m > 1 without clicks -> null
    assert long.column("reward").to_pylist() == [0.0, 1.0, 1.0, 1.0, 0.0, None, None]
    assert long.column("pscore").to_pylist() == [0.1, 0.1, 0.3, None, None, 0.2, 0.2]
    assert long.column("pscore_item_position").to_pylist() == [0.5, 0.4, 0.3, None, None, 0.25, 0.5]
    # the logged prefix probabilities; null where none is logged (never approximated)
    assert long.column("pscore_cascade").to_pylist() == [0.5, 0.1, 0.3, None, None, None, None]


def test_a_part_without_pscore_cascade_reads_it_as_null(tmp_path: Path) -> None:
    """Logs written before the column existed stay readable (and evaluable, RIPS aside)."""
    from flair_rec.logs import read_row_groups

    table = pa.Table.from_batches(
        [_to_batch({"slate_ids": [[1, 2], [3, 4]], "reward": np.array([1.0, 0.0])})]
    ).drop_columns(["pscore_cascade"])
    pq.write_table(table, tmp_path / "part-00000.parquet")
    open_decisions(tmp_path)
    batches = list(iter_decision_batches(tmp_path, columns=["reward", "pscore_cascade"]))
    assert sum(b.column("pscore_cascade").null_count for b in batches) == 2
    part = read_row_groups(tmp_path / "part-00000.parquet", [0], ["slate_ids", "pscore_cascade"])
    assert part.column_names == ["slate_ids", "pscore_cascade"]
    assert part.column("pscore_cascade").null_count == 2
    assert to_obp_long(table).column("pscore_cascade").null_count == 4
    # appending to such a log writes the new schema; both parts read together
    with DecisionLogWriter(tmp_path) as writer:
        writer.write(table)
        writer.write({"slate_ids": np.array([[5, 6]]), "pscore_cascade": np.array([[0.5, 0.25]])})
    values = pa.concat_tables(
        pa.Table.from_batches([b]) for b in iter_decision_batches(tmp_path, ["pscore_cascade"])
    ).column("pscore_cascade").to_pylist()
    assert values == [None, None, None, None, [0.5, 0.25]]


def test_obp_long_rejects_misaligned_propensities() -> None:
    table = pa.Table.from_batches(
        [_to_batch({"slate_ids": [[1, 2]], "pscore_item_position": [[0.5]]})]
    )
    with pytest.raises(LogError, match="decision row 0: 'pscore_item_position' has 1 values"):
        to_obp_long(table)


def _to_batch(columns: dict) -> pa.RecordBatch:
    from flair_rec.logs import decision_batch

    return decision_batch(columns)


def test_episode_log_append_truncate_read(tmp_path: Path) -> None:
    path = tmp_path / "run" / "episodes.parquet"
    log = EpisodeLog(path)
    assert len(log) == 0 and log.read().schema == EPISODE_SCHEMA
    rows = [
        {
            "run_id": "r",
            "agent": "flair",
            "env": "recsim",
            "seed": 1,
            "global_step": step,
            "episode": i,
            "return": float(i),
            "length": 20,
            "eval": i % 2 == 1,
            "wall_time": 0.5 * i,
        }
        for i, step in enumerate([20, 40, 60, 80])
    ]
    log.append(rows[:3])
    log.flush()
    assert pq.read_table(path).num_rows == 3
    reopened = EpisodeLog(path)  # loads what is on disk
    assert reopened.read().column("global_step").to_pylist() == [20, 40, 60]
    reopened.truncate(40)  # resume from a checkpoint at step 40
    reopened.append([rows[3], {"episode": 9, "global_step": 100}])  # missing keys are null
    reopened.flush()
    table = EpisodeLog(path).read()
    assert table.column("global_step").to_pylist() == [20, 40, 80, 100]
    assert table.column("return").to_pylist() == [0.0, 1.0, 3.0, None]
    assert table.column("eval").to_pylist() == [False, True, True, None]
    assert not [name for name in os.listdir(path.parent) if name.endswith(".tmp")]
    with pytest.raises(LogError, match="no column 'returns'"):
        reopened.append([{"returns": 1.0}])


def test_bad_episode_log_file(tmp_path: Path) -> None:
    path = tmp_path / "episodes.parquet"
    pq.write_table(pa.table({"run_id": ["x"]}), path)
    with pytest.raises(LogError, match="episode log column 'agent' is missing"):
        EpisodeLog(path)


def test_bad_decision_logs_give_log_errors(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="does not exist"):
        open_decisions(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".part-00000.parquet.tmp").write_bytes(b"half")
    with pytest.raises(LogError, match=r"empty: decision log has no part files"):
        open_decisions(tmp_path / "empty")

    missing = tmp_path / "missing"
    missing.mkdir()
    table = DECISION_SCHEMA.empty_table().drop_columns(["slate_pscore"])
    pq.write_table(table, missing / "part-00000.parquet")
    with pytest.raises(
        LogError, match="part-00000.parquet: decision log column 'slate_pscore' is missing"
    ):
        open_decisions(missing)

    wrong = tmp_path / "wrong"
    wrong.mkdir()
    fields = [pa.field("reward", pa.string()) if f.name == "reward" else f for f in DECISION_SCHEMA]
    pq.write_table(pa.schema(fields).empty_table(), wrong / "part-00000.parquet")
    with pytest.raises(LogError, match="column 'reward' has type string, expected double"):
        open_decisions(wrong)

    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / "part-00000.parquet").write_bytes(b"not parquet")
    with pytest.raises(LogError, match="not a readable Parquet file"):
        open_decisions(garbage)


def test_bad_writes_give_log_errors(tmp_path: Path) -> None:
    writer = DecisionLogWriter(tmp_path)
    with pytest.raises(LogError, match="no column 'slates'"):
        writer.write({"slates": np.zeros((2, 1))})
    with pytest.raises(LogError, match="'reward' has 3 rows, expected 2"):
        writer.write({"episode_id": np.arange(2), "reward": np.ones(3)})
    with pytest.raises(LogError, match="'slate_ids' is a list column"):
        writer.write({"slate_ids": np.arange(2)})
    with pytest.raises(LogError, match="'run_id'"):
        writer.write({"episode_id": np.arange(2), "run_id": np.zeros((2, 2))})
    writer.close()
    assert writer.parts == [] and list_parts(tmp_path) == []
    with pytest.raises(LogError, match="writer is closed"):
        writer.write({"episode_id": np.arange(2)})
