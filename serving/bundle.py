"""Model bundles: the directory ``flair-rec export`` writes and serving reads.

A bundle holds everything a serving host needs, and nothing that needs torch::

    BUNDLE/actor.onnx           state (B,S) float32 -> queries (B,k,D) float32
    BUNDLE/selection.onnx       state (B,S), items (B,n,D) -> scores (B,n)
    BUNDLE/index.faiss          ANN index over the representations; faiss ids = item ids
    BUNDLE/item_ids.npy         (N,) int64, row p of representations.npy is item_ids[p]
    BUNDLE/item_keys.parquet    string-id catalogs only: the string id of each item_ids[p]
    BUNDLE/representations.npy  (N, D) float32, what the selection network scores
    BUNDLE/manifest.json        :class:`BundleManifest`

This module imports numpy and faiss only (onnxruntime is opened by
:class:`flair_rec.serving.Recommender`).
"""

from __future__ import annotations

import json
import math
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec.errors import BundleError
from flair_rec.item_keys import ITEM_KEYS_FILE, KeyMap, read_item_keys

BUNDLE_FORMAT_VERSION = 1
ACTOR_FILE = "actor.onnx"
SELECTION_FILE = "selection.onnx"
INDEX_FILE = "index.faiss"
ITEM_IDS_FILE = "item_ids.npy"
REPRESENTATIONS_FILE = "representations.npy"
MANIFEST_FILE = "manifest.json"
BUNDLE_FILES = (ACTOR_FILE, SELECTION_FILE, INDEX_FILE, ITEM_IDS_FILE, REPRESENTATIONS_FILE,
                MANIFEST_FILE)
MAX_MANIFEST_INT = 2**40  # sizes beyond this are not a real bundle
# manifest field annotation -> the JSON type it must have (ints are checked separately)
_FIELD_TYPES: dict[str, type | tuple[type, ...]] = {
    "str": str, "float": (int, float), "dict[str, Any]": dict, "dict[str, str]": dict,
    "list[dict[str, Any]]": list}
_TYPE_WORDS = {"str": "a string", "float": "a number", "dict[str, Any]": "a JSON object",
               "dict[str, str]": "a JSON object", "list[dict[str, Any]]": "a JSON list"}


@dataclass(frozen=True)
class BundleManifest:
    """What ``manifest.json`` of a bundle records."""

    format_version: int
    """Bundle layout version; serving refuses versions it does not know."""
    agent: str
    """Registry name of the exported agent (``flair``, ``ddpg-knn``, ...)."""
    state_dim: int
    """S: length of the (flattened) state the actor takes."""
    dim: int
    """D: dimension of item representations and of the actor's queries."""
    k: int
    """Candidates per decision (the agent's k): ``num_queries * neighbours_per_query``."""
    num_queries: int
    """q: queries the actor emits per state (k for FLAIR, 1 for the k-NN baselines)."""
    m: int
    """Default slate size (the training run's)."""
    num_items: int
    """N: number of items in the index and in ``representations.npy``."""
    neighbours_per_query: int
    """Nearest items each query contributes as candidates (1 for FLAIR; k for DDPG k-NN)."""
    normalization: dict[str, Any]
    """The catalog normaliser (``Normalizer.to_dict()``) that produced the representations."""
    opset: int
    """ONNX opset of both graphs."""
    catalog_sha256: str
    """Content hash of the catalog the run was trained on."""
    run: str
    """The training run folder the bundle was exported from."""
    exported_at: str
    """UTC time of the export (ISO 8601)."""
    policy_version: str
    """Content hash of the two graphs (first 16 hex digits): logged with every slate."""
    index_version: str
    """Content hash of the index and the item table (first 16 hex digits)."""
    representations_sha256: str = ""
    """``sha256_arrays(item_ids, representations)``, checked on load when set."""
    files: dict[str, str] = field(default_factory=dict)
    """sha256 (hex) of every other file of the bundle, verified once at load; bundles
    written before it was recorded are verified by ``policy_version``, ``index_version``
    and ``representations_sha256``."""
    index: dict[str, Any] = field(default_factory=dict)
    """Index description: ``kind``, ``metric`` and its parameters (e.g. ``efSearch``)."""
    run_id: str = ""
    """Run identifier logged with every served slate (``run_id`` column)."""
    parity_max_abs_diff: float = 0.0
    """Largest |onnxruntime - torch| measured at export over random states."""
    flair_rec_version: str = ""
    """Version of flair-rec that wrote the bundle."""
    catalog_options: dict[str, Any] = field(default_factory=dict)
    """How the training catalog file is read: ``id_col`` and ``embedding_cols`` (what
    ``flair-rec collect --catalog`` uses unless told otherwise)."""
    id_type: str = "int64"
    """The catalog's ids: ``int64`` (``item_ids.npy`` are the ids) or ``string`` (the ids
    are the strings of ``item_keys.parquet``; ``item_ids.npy`` holds their dense ids)."""
    training_catalog_sha256: str = ""
    """After ``flair-rec bundle update``: the ``catalog_sha256`` of the catalog the run was
    trained on (``catalog_sha256`` then names the served, updated catalog); empty before."""
    updates: list[dict[str, Any]] = field(default_factory=list)
    """One record per ``flair-rec bundle update``, oldest first: ``at``,
    ``previous_index_version``, ``index_version``, ``added``, ``retired``, ``add_file``,
    ``added_sha256``, ``retire_file``, ``retired_sha256``, ``index_method``."""

    def to_dict(self) -> dict[str, Any]:
        """The manifest as written to ``manifest.json``."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = MANIFEST_FILE) -> BundleManifest:
        """Validate a parsed manifest (names the file and the field on error)."""
        if not isinstance(data, dict):
            raise BundleError(f"{source}: expected a JSON object, got {type(data).__name__}")
        known = {f.name: f for f in fields(cls)}
        required = [f.name for f in fields(cls)
                    if f.default is MISSING and f.default_factory is MISSING]
        missing = [name for name in required if name not in data]
        if missing:
            raise BundleError(f"{source}: missing field '{missing[0]}'")
        version = data["format_version"]
        if version != BUNDLE_FORMAT_VERSION:
            raise BundleError(f"{source}: field 'format_version' is {version!r}, this flair-rec "
                              f"reads version {BUNDLE_FORMAT_VERSION}")
        for name in ("state_dim", "dim", "k", "num_queries", "m", "num_items",
                     "neighbours_per_query", "opset"):
            value = data[name]
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise BundleError(f"{source}: field '{name}' must be a positive integer, "
                                  f"got {value!r}")
            if value > MAX_MANIFEST_INT:
                raise BundleError(f"{source}: field '{name}' is {value}, larger than "
                                  f"{MAX_MANIFEST_INT}")
        for f in fields(cls):
            kind = _FIELD_TYPES.get(f.type)
            if f.name not in data or kind is None:
                continue
            value = data[f.name]
            if not isinstance(value, kind) or isinstance(value, bool):
                raise BundleError(f"{source}: field '{f.name}' must be {_TYPE_WORDS[f.type]}, "
                                  f"got {value!r}"[:300])
            if f.type == "float" and not math.isfinite(value):
                raise BundleError(f"{source}: field '{f.name}' must be finite, got {value!r}")
        if data.get("id_type", "int64") not in ("int64", "string"):
            raise BundleError(f"{source}: field 'id_type' must be 'int64' or 'string', got "
                              f"{data['id_type']!r}"[:300])
        for name, digest in data.get("files", {}).items():
            if (name not in (*BUNDLE_FILES, ITEM_KEYS_FILE) or name == MANIFEST_FILE
                    or not isinstance(digest, str)):
                raise BundleError(f"{source}: field 'files' entry {name!r}: {digest!r} is not "
                                  f"the sha256 of a bundle file"[:300])
        return cls(**{name: value for name, value in data.items() if name in known})



def read_manifest(bundle_dir: str | Path) -> BundleManifest:
    """Read and validate ``BUNDLE/manifest.json``."""
    bundle_dir = Path(bundle_dir)
    path = bundle_dir / MANIFEST_FILE
    text = str(bundle_dir)
    if "\0" in text:
        raise BundleError(f"{text[:200]!r}: a path cannot hold a NUL character")
    try:
        is_dir = bundle_dir.is_dir()
    except OSError as exc:  # e.g. ENAMETOOLONG
        raise BundleError(f"{text[:200]}: cannot be opened ({exc.strerror})") from None
    if not is_dir:
        raise BundleError(f"{text[:300]}: not a bundle directory (run `flair-rec export` "
                          f"first)")
    if not path.is_file():
        raise BundleError(f"{bundle_dir}: missing {MANIFEST_FILE}; not a flair-rec bundle")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: bad UTF-8, bad JSON,
        # an integer of too many digits; RecursionError: arrays nested too deeply
        reason = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)[:200]
        raise BundleError(f"{path}: cannot be read as JSON ({reason})") from None
    return BundleManifest.from_dict(data, source=str(path))


@dataclass
class Bundle:
    """An opened, validated bundle: manifest, paths, item table and index."""

    directory: Path
    manifest: BundleManifest
    item_ids: np.ndarray  # (N,) int64
    representations: np.ndarray  # (N, D) float32
    index: Any  # faiss.Index; search returns item ids
    item_keys: KeyMap | None = None  # string-id catalogs: position <-> string id

    @property
    def actor_path(self) -> Path:
        return self.directory / ACTOR_FILE

    @property
    def selection_path(self) -> Path:
        return self.directory / SELECTION_FILE


def load_bundle(bundle_dir: str | Path, *, verify_hash: bool = True) -> Bundle:
    """Open a bundle and check that its parts agree with the manifest and each other.

    Raises :class:`BundleError` naming the file and what is wrong: a missing file,
    ids / representations of the wrong shape or dtype, an index of another size or
    dimension, or (``verify_hash``) representations that are not those exported.
    """
    import faiss

    bundle_dir = Path(bundle_dir)
    manifest = read_manifest(bundle_dir)
    for name in BUNDLE_FILES:
        if not (bundle_dir / name).is_file():
            raise BundleError(f"{bundle_dir}: missing {name}; re-export the bundle")
    item_ids = _load_npy(bundle_dir / ITEM_IDS_FILE)
    representations = _load_npy(bundle_dir / REPRESENTATIONS_FILE)
    n, d = manifest.num_items, manifest.dim
    if item_ids.dtype != np.int64 or item_ids.shape != (n,):
        raise BundleError(f"{bundle_dir / ITEM_IDS_FILE}: expected ({n},) int64 (manifest "
                          f"num_items), got {item_ids.shape} {item_ids.dtype}")
    if representations.dtype != np.float32 or representations.shape != (n, d):
        raise BundleError(f"{bundle_dir / REPRESENTATIONS_FILE}: expected ({n}, {d}) float32, "
                          f"got {representations.shape} {representations.dtype}")
    if len(np.unique(item_ids)) != n:
        raise BundleError(f"{bundle_dir / ITEM_IDS_FILE}: item ids are not unique")
    item_keys = None
    if manifest.id_type == "string":
        if not (bundle_dir / ITEM_KEYS_FILE).is_file():
            raise BundleError(f"{bundle_dir}: missing {ITEM_KEYS_FILE} (manifest id_type is "
                              f"'string'); re-export the bundle")
        item_keys = KeyMap(read_item_keys(bundle_dir / ITEM_KEYS_FILE, n, BundleError))
    if verify_hash:
        _verify_files(bundle_dir, manifest)
    if verify_hash and manifest.representations_sha256:
        from flair_rec.utils import sha256_arrays

        if sha256_arrays(item_ids, representations) != manifest.representations_sha256:
            raise BundleError(f"{bundle_dir}: {ITEM_IDS_FILE}/{REPRESENTATIONS_FILE} do not match "
                              f"manifest field 'representations_sha256'; re-export the bundle")
    try:
        index = faiss.read_index(str(bundle_dir / INDEX_FILE))
    except RuntimeError as exc:
        raise BundleError(f"{bundle_dir / INDEX_FILE}: not a faiss index "
                          f"({str(exc).splitlines()[0]})") from exc
    if index.ntotal != n or index.d != d:
        raise BundleError(f"{bundle_dir / INDEX_FILE}: holds {index.ntotal} vectors of dimension "
                          f"{index.d}, manifest says {n} of dimension {d}")
    ids = index_ids(index)
    if not np.array_equal(np.sort(ids), np.sort(item_ids)):
        stray = np.setdiff1d(ids, item_ids)
        what = (f"id {int(stray[0])}, which {ITEM_IDS_FILE} does not hold" if len(stray)
                else f"other ids than {ITEM_IDS_FILE}")
        raise BundleError(f"{bundle_dir / INDEX_FILE}: the index returns {what}; re-export "
                          f"the bundle")
    return Bundle(directory=bundle_dir, manifest=manifest, item_ids=item_ids,
                  representations=representations, index=index, item_keys=item_keys)


def index_ids(index: Any) -> np.ndarray:
    """The item ids a faiss index answers with (any order): its id map (``IndexIDMap``), the
    ids in an IVF index's inverted lists, or ``0..ntotal-1`` for an index without ids."""
    import faiss

    if hasattr(index, "id_map"):
        return faiss.vector_to_array(index.id_map).astype(np.int64)
    ivf = faiss.try_extract_index_ivf(index)
    if ivf is None:
        return np.arange(index.ntotal, dtype=np.int64)
    parts = [np.zeros(0, dtype=np.int64)]
    for lst in range(ivf.nlist):
        size = ivf.invlists.list_size(lst)
        if size:
            parts.append(faiss.rev_swig_ptr(ivf.invlists.get_ids(lst), size).copy())
    return np.concatenate(parts).astype(np.int64)


def _verify_files(bundle_dir: Path, manifest: BundleManifest) -> None:
    """Every part's sha256 against the manifest: one line naming the first changed file."""
    from flair_rec.utils import sha256_file, sha256_files

    where = bundle_dir / MANIFEST_FILE
    if manifest.files:
        blank = [name for name, digest in manifest.files.items() if not digest.strip()]
        if blank:
            raise BundleError(f"{where}: field 'files' has a blank sha256 of {blank[0]}; "
                              f"re-export the bundle"[:300])
        names = BUNDLE_FILES + ((ITEM_KEYS_FILE,) if manifest.id_type == "string" else ())
        for name in names:
            if name == MANIFEST_FILE:
                continue
            want = manifest.files.get(name)
            if want is None:
                raise BundleError(f"{where}: field 'files' has no sha256 of {name}; re-export "
                                  f"the bundle")
            got = sha256_file(bundle_dir / name)
            if got != want:
                raise BundleError(f"{bundle_dir / name}: sha256 {got[:12]} does not match "
                                  f"{MANIFEST_FILE} ({want[:12]}); the file changed after "
                                  f"export: re-export the bundle")
        return
    # bundles exported before 'files' was recorded: the versions are digests of the parts
    for name in ("policy_version", "index_version", "representations_sha256"):
        if not getattr(manifest, name).strip():  # a blank digest would verify nothing
            raise BundleError(f"{where}: field 'files' is empty and field '{name}' is blank: "
                              f"nothing verifies the bundle's files; re-export the bundle")
    for version, names in (("policy_version", (ACTOR_FILE, SELECTION_FILE)),
                           ("index_version", (INDEX_FILE, ITEM_IDS_FILE))):
        want = getattr(manifest, version)
        got = sha256_files(*(bundle_dir / name for name in names))[: len(want)]
        if got != want:
            raise BundleError(f"{bundle_dir / names[0]} / {names[1]}: sha256 {got} does not "
                              f"match {MANIFEST_FILE} field '{version}' ({want}); the files "
                              f"changed after export: re-export the bundle")


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:  # an empty file is an EOFError
        raise BundleError(f"{path}: cannot be read as a .npy array ({exc})") from exc
