"""Normalisers of item representations (fitted on the training catalog, reused on new
items and at serving time)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from flair_rec.catalog.constants import NORMALIZATIONS, check_choice
from flair_rec.errors import CatalogError


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension normalisation of representations, fitted on the catalog.

    The same object (stored in manifests through ``to_dict``) is applied to
    queries, so catalog and queries live in one space.
    """

    kind: str
    """``"minmax"`` (per dimension to [0, 1], the paper's choice), ``"zscore"``, ``"l2"`` or
    ``"none"``."""
    params: dict[str, list[float]] = field(default_factory=dict)
    """Fitted parameters: ``low``/``high`` (minmax), ``mean``/``std`` (zscore); empty otherwise."""

    @classmethod
    def fit(cls, x: np.ndarray, kind: str) -> Normalizer:
        """Fit on ``x`` (N, D)."""
        check_choice("normalization", kind, NORMALIZATIONS)
        x = np.asarray(x, dtype=np.float32)
        if kind == "minmax":
            low, high = x.min(axis=0), x.max(axis=0)  # (D,)
            return cls(kind, {"low": _floats(low), "high": _floats(high)})
        if kind == "zscore":
            mean = x.mean(axis=0, dtype=np.float64)
            std = x.std(axis=0, dtype=np.float64)
            return cls(kind, {"mean": _floats(mean), "std": _floats(std)})
        return cls(kind, {})

    @property
    def dim(self) -> int | None:
        """Dimension the parameters were fitted on (``None`` for kinds without parameters)."""
        for values in self.params.values():
            return len(values)
        return None

    def transform(self, x: np.ndarray) -> np.ndarray:
        """Normalise ``x`` (..., D) -> (..., D) float32."""
        x = np.asarray(x, dtype=np.float32)
        dim = self.dim
        if dim is not None and x.shape[-1] != dim:
            raise CatalogError(
                f"normalizer ({self.kind}): input has dimension {x.shape[-1]}, expected {dim}"
            )
        if self.kind == "minmax":
            low = np.asarray(self.params["low"], dtype=np.float32)
            span = np.asarray(self.params["high"], dtype=np.float32) - low
            # Constant dimensions carry no information: map them to 0 rather than divide by 0.
            span = np.where(span > 0, span, np.float32(1.0))
            return ((x - low) / span).astype(np.float32, copy=False)
        if self.kind == "zscore":
            mean = np.asarray(self.params["mean"], dtype=np.float32)
            std = np.asarray(self.params["std"], dtype=np.float32)
            std = np.where(std > 0, std, np.float32(1.0))
            return ((x - mean) / std).astype(np.float32, copy=False)
        if self.kind == "l2":
            norms = np.linalg.norm(x, axis=-1, keepdims=True)
            return (x / np.maximum(norms, np.float32(1e-12))).astype(np.float32, copy=False)
        return x.copy()

    def to_dict(self) -> dict:
        """JSON-ready ``{"kind", "params"}`` (what index manifests and bundles store)."""
        return {"kind": self.kind, "params": {k: list(v) for k, v in self.params.items()}}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        """The inverse of :meth:`to_dict`; CatalogError on a malformed record."""
        try:
            kind = d["kind"]
            params = {str(k): [float(v) for v in vs] for k, vs in d.get("params", {}).items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise CatalogError(f"bad normalization record {d!r}: {exc}") from None
        check_choice("normalization", kind, NORMALIZATIONS)
        return cls(kind, params)


def _floats(values: np.ndarray) -> list[float]:
    # float32 -> python float is exact, so a JSON round trip restores the same float32 values.
    return [float(v) for v in np.asarray(values, dtype=np.float32)]


# the public names, which flair_rec.catalog re-exports
__all__ = ["Normalizer"]
