"""Deliberate thread settings.

torch, faiss (OpenMP) and onnxruntime each default to one thread per core and
oversubscribe a small machine when they run in one process. We set their
counts on purpose:

* training: torch gets ``n`` intra-op threads, faiss gets 1 (its searches are
  tiny batches where OpenMP start-up costs more than it saves);
* serving: onnxruntime sessions get 1 intra-op thread per session, faiss 1,
  so per-request latency is not spent waking thread pools;
* index builds and benchmarks of batched throughput may raise faiss to all cores
  (``faiss_threads``, a context manager).

``configure_threads`` is idempotent and imports only what is installed.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


def configure_threads(torch_threads: int | None = None, faiss_threads: int = 1,
                      blas_threads: int = 1) -> None:
    """Set thread counts for torch (if imported/installed), faiss and numpy's BLAS.

    ``torch_threads=None`` leaves torch at ``min(2, cores)``. numpy's BLAS (OpenBLAS) gets
    ``blas_threads``: its idle threads spin while torch or faiss computes, so with one
    thread per core each a (16 x 30) @ (30 x 10 000) product in RecSim's references cost
    10x the CPU time of the one-thread product (4.4 ms against 0.4 ms, measured).
    """
    cores = os.cpu_count() or 1
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=max(1, blas_threads), user_api="blas")
    try:
        import faiss

        faiss.omp_set_num_threads(max(1, faiss_threads))
    except ImportError:  # pragma: no cover - faiss is a hard dependency
        pass
    if torch_threads is None:
        torch_threads = min(2, cores)
    # Only touch torch if the caller already uses it: never import it on the serving path.
    if sys.modules.get("torch") is not None:
        import torch  # only when asked to: serving configures threads without torch

        torch.set_num_threads(max(1, torch_threads))
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:
            # Only settable before the first parallel op; keep what is set.
            pass


def onnx_session_options(intra_op_threads: int = 1):
    """onnxruntime ``SessionOptions`` tuned for per-request latency."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


@contextlib.contextmanager
def faiss_threads(num_threads: int | None) -> Iterator[None]:
    """Temporarily run faiss with ``num_threads`` OpenMP threads (``None``: all cores)."""
    import faiss

    previous = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(max(1, num_threads or os.cpu_count() or 1))
    try:
        yield
    finally:
        faiss.omp_set_num_threads(previous)
