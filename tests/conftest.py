"""Shared pytest set-up: deliberate thread counts so torch, faiss and
onnxruntime do not oversubscribe the 2-core machine."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from flair_rec.threads import configure_threads  # noqa: E402

configure_threads(torch_threads=1, faiss_threads=1)
