"""The decision log as a stream of batches: *slices* (consecutive row groups of one part
file, at most ``batch_size`` rows) read ahead in a thread, each batch with the log row number
of its first decision."""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from flair_rec.logs import open_decisions, read_row_groups

BatchSource = Callable[[Sequence[str]], Iterator[pa.RecordBatch]]


Stream = Callable[[Sequence[str]], Iterator[tuple[int, pa.RecordBatch]]]


READ_AHEAD_BATCHES = 2  # record batches decoded ahead of the evaluator (one reader thread)


@dataclass(frozen=True)
class LogSlice:
    """Consecutive row groups of one part file: the unit a shard of the log is made of."""

    path: str
    row_groups: tuple[int, ...]
    first_row: int  # row number of its first decision in the whole log
    num_rows: int


def plan_slices(files: Sequence[str | Path], batch_size: int) -> list[LogSlice]:
    """Cut the parts into slices of whole row groups, at most ``batch_size`` rows each (a row
    group larger than that is a slice of its own, read in ``batch_size`` batches)."""
    import pyarrow.parquet as pq

    slices: list[LogSlice] = []
    row = 0
    for path in files:
        metadata = pq.ParquetFile(path).metadata
        groups: list[int] = []
        count = 0
        for index in range(metadata.num_row_groups):
            rows = metadata.row_group(index).num_rows
            if groups and count + rows > batch_size:
                slices.append(LogSlice(str(path), tuple(groups), row, count))
                row, groups, count = row + count, [], 0
            groups.append(index)
            count += rows
        if groups:
            slices.append(LogSlice(str(path), tuple(groups), row, count))
            row += count
    return slices


def slice_batches(slices: Sequence[LogSlice], columns: Sequence[str],
                  batch_size: int) -> Iterator[tuple[int, pa.RecordBatch]]:
    """``(first_row, batch)`` for every slice, one batch per slice (``batch_size`` at most)."""

    for part in slices:
        table = read_row_groups(part.path, part.row_groups, columns).combine_chunks()
        offset = 0
        for batch in table.to_batches(max_chunksize=batch_size):
            if batch.num_rows:
                yield part.first_row + offset, batch
            offset += batch.num_rows


def slice_stream(slices: Sequence[LogSlice], batch_size: int) -> Stream:
    """A :data:`Stream` over ``slices``, decoded ahead in a reader thread."""
    def stream(columns: Sequence[str]) -> Iterator[tuple[int, pa.RecordBatch]]:
        return read_ahead(slice_batches(slices, columns, batch_size), READ_AHEAD_BATCHES)

    return stream


def numbered(source: BatchSource) -> Stream:
    """Number the batches of a plain batch source consecutively from row 0."""
    def stream(columns: Sequence[str]) -> Iterator[tuple[int, pa.RecordBatch]]:
        row = 0
        for batch in source(columns):
            yield row, batch
            row += batch.num_rows

    return stream


def read_ahead(items: Iterator[Any], depth: int) -> Iterator[Any]:
    """Iterate ``items`` in a background thread, at most ``depth`` ahead of the consumer.

    Parquet decoding releases the GIL, so reading overlaps the evaluation. Exceptions are
    re-raised in the consumer; closing the generator early stops the reader.
    """
    done = object()
    buffer: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: Any) -> bool:
        while not stop.is_set():
            try:
                buffer.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            for item in items:
                if not put(item):
                    return
            put(done)
        except BaseException as exc:  # handed to the consumer
            put(exc)

    thread = threading.Thread(target=run, name="decision-log-reader", daemon=True)
    thread.start()
    try:
        while True:
            item = buffer.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


def log_slices(log_dir: str | Path, batch_size: int) -> tuple[list[LogSlice], Callable[[int], str]]:
    """The slices of a decision log directory and a function naming a row's place in it."""

    # LogError: missing directory, no parts, a part missing a column or with another type.
    files = open_decisions(log_dir).files
    slices = plan_slices(files, batch_size)
    starts = [(part.first_row, Path(part.path).name) for part in slices
              if part.row_groups[0] == 0]

    def locate(row: int) -> str:
        index = max(i for i, (first, _) in enumerate(starts) if first <= row) if starts else -1
        if index < 0:
            return str(row)
        first, name = starts[index]
        return f"{row} ({name})" if first == 0 else f"{row} (row {row - first} of {name})"

    return slices, locate


def with_progress(stream: Stream, total: int, progress: Callable[[str, int, int], None]
                   ) -> Stream:
    """``stream`` that reports ``progress(pass, rows done, total)`` as batches go by (the
    scan pass first, then the estimation pass)."""
    passes = iter(("scan", "estimate"))

    def reporting(columns: Sequence[str]) -> Iterator[tuple[int, pa.RecordBatch]]:
        name, done = next(passes, "estimate"), 0
        for first_row, batch in stream(columns):
            yield first_row, batch
            done += batch.num_rows
            progress(name, done, total)

    return reporting
