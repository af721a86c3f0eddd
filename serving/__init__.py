"""Serving: model bundles, ``Recommender`` and the HTTP app. Never imports torch.

``Recommender`` needs numpy, onnxruntime and faiss; ``create_app`` (FastAPI) is
imported on first use so that batch users of ``Recommender`` do not pay for it.
"""

from __future__ import annotations

from typing import Any

from flair_rec.serving.bundle import Bundle, BundleManifest, load_bundle, read_manifest
from flair_rec.serving.recommender import Recommendation, Recommender

__all__ = ["Bundle", "BundleManifest", "Recommendation", "Recommender", "create_app",
           "load_bundle", "read_manifest"]


def __getattr__(name: str) -> Any:
    if name == "create_app":
        from flair_rec.serving.app import create_app

        return create_app
    raise AttributeError(f"module 'flair_rec.serving' has no attribute {name!r}")
