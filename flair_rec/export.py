"""Export a trained run to a model bundle (docs/bundle.md) that serving reads without torch.

``export_bundle(run_dir, out_dir)`` loads the run (``flair_rec.training.load_run``),
takes the agent's ``retrieval_module()`` and ``selection_module()`` and writes,
atomically (a temporary directory swapped into place),

* ``actor.onnx``      ``state (B,S) -> queries (B,q,D)``, dynamic batch axis;
* ``selection.onnx``  ``state (B,S), items (B,n,D) -> scores (B,n)``, dynamic B and n;
* ``index.faiss``     faiss index over the representations, faiss ids = item ids;
* ``item_ids.npy``, ``representations.npy`` and ``manifest.json``
  (:class:`flair_rec.serving.bundle.BundleManifest`).

The manifest records the sha256 of every other file of the bundle (``files``);
serving verifies them at load. ``--overwrite`` replaces only a folder that is a
bundle (its ``manifest.json`` reads as one), never the run folder or a folder that
contains it. The bundle is written into a temporary folder beside it and swapped in
under the bundle's writer lock (:mod:`flair_rec.folder_swap`), so a kill leaves the
previous bundle or the new one, and what a killed writer left is put back or removed by
the next export or ``bundle update`` of the same bundle. A policy whose weights hold NaN
or infinity is refused. The bundle's files and folder get the modes a plain ``open()`` /
``mkdir()`` would give them (the umask applies).

Both graphs are checked with ``onnx.checker`` and onnxruntime is compared with
torch on random states, batch 1 and batch 256 (``max |ort - torch| <= 1e-5``,
else :class:`BundleError`). The graphs are exported with the TorchScript-based
exporter (``dynamo=False``): torch 2.13's default ``torch.export`` exporter
needs ``onnxscript`` and buys nothing for these static MLP graphs.
"""

from __future__ import annotations

# torch (and flair_rec.training, which imports it), onnx, onnxruntime and faiss are imported
# inside the functions that use them: ``flair-rec bundle update`` uses this module's bundle
# helpers on a serving host without torch (docs/layout.md "Import rules").
import copy
import datetime as _dt
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from flair_rec import __version__
from flair_rec.catalog import ItemCatalog, ItemIndex, Normalizer, resolve_index_kind
from flair_rec.errors import BundleError, CheckpointError, FlairError, UsageError
from flair_rec.folder_swap import new_version, writer_lock
from flair_rec.item_keys import ITEM_KEYS_FILE, write_item_keys
from flair_rec.serving.bundle import (
    ACTOR_FILE,
    BUNDLE_FILES,
    BUNDLE_FORMAT_VERSION,
    INDEX_FILE,
    ITEM_IDS_FILE,
    MANIFEST_FILE,
    REPRESENTATIONS_FILE,
    SELECTION_FILE,
    BundleManifest,
    read_manifest,
)
from flair_rec.threads import onnx_session_options
from flair_rec.utils import (
    atomic_write_json,
    sha256_arrays,
    sha256_file,
    sha256_files,
)

DEFAULT_OPSET = 17
PARITY_TOLERANCE = 1e-5
PARITY_STATES = 256


def export_bundle(run_dir: str | Path, out_dir: str | Path, *, overwrite: bool = False,
                  index_kind: str = "auto", opset: int = DEFAULT_OPSET,
                  catalog: str | Path | None = None, embedding_cols: list[str] | None = None,
                  id_col: str | None = None, progress: Any = None) -> Path:
    """Export the trained run in ``run_dir`` to a bundle directory ``out_dir``.

    ``catalog`` (with ``embedding_cols`` / ``id_col``, default: how the run read it): the
    training catalog at another path (moved since training); it must hash to the run's.

    Refuses (``CheckpointError``) a run without a checkpoint, and
    (``BundleError``) an agent without a retrieval actor (DQN oracle), a
    continuous-action run, or representations that do not match the run's catalog.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise CheckpointError(f"{run_dir}: run directory not found")
    check_bundle_target(out_dir, overwrite=overwrite, protected=(run_dir,))
    if not (run_dir / "checkpoint.pt").is_file():
        raise CheckpointError(f"{run_dir}: no checkpoint.pt; train the run (flair-rec train "
                              f"--out {run_dir}) before exporting it")
    from flair_rec.training import load_run

    run = load_run(run_dir)
    agent = run.agent
    name = run.config.agent
    spec = agent.spec
    if not spec.discrete:
        raise BundleError(f"{run_dir}: agent '{name}' acts in a continuous env; bundles serve "
                          f"item catalogs only")
    representations, item_ids = run.representations, run.item_ids
    if representations is None or item_ids is None:
        raise CheckpointError(f"{run_dir}: no representations.npy / item_ids.npy / catalog.json")
    representations = np.ascontiguousarray(representations, dtype=np.float32)
    item_ids = np.ascontiguousarray(item_ids, dtype=np.int64)
    if representations.shape != spec.representations.shape or not np.array_equal(
            representations, spec.representations):
        raise BundleError(f"{run_dir / 'representations.npy'}: does not match the "
                          f"representations the agent was trained on")
    catalog_info = dict(run.catalog_info or {})
    if embedding_cols is not None:
        catalog_info["embedding_cols"] = list(embedding_cols)
    if id_col is not None:
        catalog_info["id_col"] = id_col
    if catalog is not None:
        if not Path(catalog).is_file():
            raise BundleError(f"--catalog {catalog}: no such file")
        catalog_info["source"] = str(Path(catalog).resolve())
    _check_catalog(run_dir, catalog_info, item_ids, representations,
                   required=catalog is not None)
    try:
        retrieval = agent.retrieval_module()
    except FlairError as exc:
        raise BundleError(f"{run_dir}: agent '{name}' cannot be exported: {exc}") from exc
    selection = agent.selection_module()
    return write_bundle(
        out_dir,
        retrieval=retrieval,
        selection=selection,
        state_dim=spec.state_dim,
        item_ids=item_ids,
        representations=representations,
        agent=name,
        k=int(agent.config.k),
        m=int(spec.slate_size),
        normalization=catalog_info.get("normalizer") or {},
        catalog_sha256=str(catalog_info.get("sha256", "")),
        run=str(run_dir.resolve()),
        run_id=str(run.run_id or run_dir.name),
        item_keys=run.item_keys,
        progress=progress,
        catalog_options={key: catalog_info[key] for key in ("id_col", "embedding_cols")
                         if catalog_info.get(key)},
        index_kind=index_kind,
        opset=opset,
        overwrite=overwrite,
        protected=(run_dir,),
    )


def check_bundle_target(out_dir: str | Path, *, overwrite: bool,
                        protected: tuple[Path, ...] = ()) -> None:
    """Refuse an ``--out`` that must not be written: an existing folder without
    ``--overwrite``, anything but a bundle with it, or a ``protected`` folder (the run)
    or a folder containing one."""
    out_dir = Path(out_dir)
    target = out_dir.resolve()
    for folder in protected:
        folder = Path(folder).resolve()
        if folder == target or target in folder.parents:
            raise BundleError(f"--out {out_dir}: is the run folder {folder} or contains it; "
                              f"write the bundle to another folder")
    if not out_dir.exists() and not out_dir.is_symlink():
        return
    if not overwrite:
        raise BundleError(f"{out_dir}: already exists (pass --overwrite to replace it)")
    if not out_dir.is_dir() or out_dir.is_symlink():
        raise BundleError(f"{out_dir}: is not a bundle folder; --overwrite replaces only a "
                          f"bundle written by flair-rec export")
    try:
        read_manifest(out_dir)
    except BundleError as exc:
        raise BundleError(f"{out_dir}: is not a flair-rec bundle, refusing to replace it with "
                          f"--overwrite ({exc})") from None


def _check_catalog(run_dir: Path, info: dict[str, Any], item_ids: np.ndarray,
                   representations: np.ndarray, *, required: bool = False) -> None:
    """Refuse representations that are not those of the run's catalog (``catalog.json``).

    Without a catalog file the run records ``sha256_arrays(item_ids, representations)``;
    with one, the catalog (if still on disk) must hash to the recorded sha and its
    normalised embeddings must be the representations.
    """
    where = run_dir / "catalog.json"
    if len(item_ids) != len(representations):
        raise BundleError(f"{run_dir}: {len(item_ids)} item ids but {len(representations)} "
                          f"representations")
    for name, value in (("num_items", representations.shape[0]),
                        ("dim", representations.shape[1])):
        if name in info and int(info[name]) != int(value):
            raise BundleError(f"{where}: field '{name}' is {info[name]}, representations.npy "
                              f"has {value}")
    sha = info.get("sha256")
    source = info.get("source")
    if not sha:
        raise BundleError(f"{where}: missing field 'sha256'; cannot check the representations")
    if not source and required:
        raise BundleError(f"{where}: the run was trained on generated items, not a catalog "
                          f"file; export it without --catalog")
    if not source:
        if sha256_arrays(item_ids, representations) != sha:
            raise BundleError(f"{run_dir}: item_ids.npy/representations.npy do not match "
                              f"{where.name} field 'sha256'; the run folder is inconsistent")
        return
    if not Path(source).is_file():
        return  # the catalog moved; the checkpoint's own representations were checked above
    catalog = ItemCatalog.read(source, normalization="none",
                               embedding_cols=info.get("embedding_cols") or None,
                               id_col=info.get("id_col") or None)
    if catalog.sha256 != sha:
        raise BundleError(f"{source}: catalog changed since training (sha256 {catalog.sha256[:12]}"
                          f" != {where.name} {str(sha)[:12]}); export needs the trained catalog")
    expected = Normalizer.from_dict(info["normalizer"]).transform(catalog.embeddings)
    if (not np.array_equal(catalog.item_ids, item_ids)
            or not np.allclose(expected, representations, atol=1e-6)):
        raise BundleError(f"{run_dir / 'representations.npy'}: does not match catalog {source} "
                          f"with the run's normaliser")


def write_bundle(
    out_dir: str | Path, *, retrieval: Any, selection: Any, state_dim: int,
    item_ids: np.ndarray, representations: np.ndarray, agent: str, k: int, m: int = 1,
    normalization: dict[str, Any] | None = None,
    catalog_sha256: str = "",
    run: str = "",
    run_id: str = "",
    item_keys: np.ndarray | None = None,
    catalog_options: dict[str, Any] | None = None,
    index: Any = None,
    index_kind: str = "auto",
    index_params: dict[str, Any] | None = None,
    opset: int = DEFAULT_OPSET,
    overwrite: bool = False,
    parity_seed: int = 0,
    protected: tuple[Path, ...] = (),
    progress: Any = None,
) -> Path:
    """Write a bundle from torch modules and the item table (what ``export_bundle`` uses).

    ``retrieval``: ``state (B,S) -> queries (B,q,D)``; ``selection``:
    ``state (B,S), items (B,n,D) -> scores (B,n)``; ``item_ids`` ``(N,)`` int64;
    ``representations`` ``(N, D)`` float32; ``item_keys`` ``(N,)`` the string ids of a
    string-id catalog (``item_keys.parquet``). ``index`` is an optional prebuilt faiss
    index whose ids are the item ids (else one of ``index_kind`` is built). ``overwrite``
    replaces an existing bundle only (never a ``protected`` folder or one containing it).
    """

    out_dir = Path(out_dir)
    check_bundle_target(out_dir, overwrite=overwrite, protected=protected)
    item_ids, representations = _checked_items(item_ids, representations, item_keys, opset)
    num_items, dim = representations.shape
    retrieval = copy.deepcopy(retrieval).eval()
    selection = copy.deepcopy(selection).eval()
    num_queries = _num_queries(retrieval, state_dim=state_dim, dim=dim, k=k, m=m)
    neighbours_per_query = k // num_queries
    _check_finite_weights(run, retrieval=retrieval, selection=selection)
    with writer_lock(out_dir, what="bundle"):
        check_bundle_target(out_dir, overwrite=overwrite, protected=protected)
        with new_version(out_dir) as tmp:
            _export_onnx(retrieval, selection, tmp, state_dim=state_dim, k=k, dim=dim, opset=opset)
            exported_at = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            _add_metadata(tmp, {
                "agent": agent, "run_id": run_id, "run": run, "exported_at": exported_at,
                "state_dim": state_dim, "dim": dim, "k": k, "num_queries": num_queries,
                "neighbours_per_query": neighbours_per_query, "m": m, "num_items": num_items,
                "normalization": normalization or {}, "catalog_sha256": catalog_sha256,
                "id_type": "int64" if item_keys is None else "string"})
            stage = progress.stage if progress is not None else (lambda _message: None)
            stage("ONNX graphs written and checked")
            parity = _check_parity(retrieval, selection, tmp, state_dim=state_dim, k=k,
                                   representations=representations, seed=parity_seed)
            stage(f"onnxruntime vs torch parity checked (max |diff| {parity:.2g})")
            if index is None:
                index, index_info = build_index(representations, item_ids, kind=index_kind,
                                                **(index_params or {}))
            else:
                index_info = describe_index(index)
            _check_index(index, item_ids, representations)
            stage(f"{index_info.get('kind')} index over {num_items} items built")
            index_version = write_item_parts(tmp, index, item_ids, representations, item_keys)
            manifest = BundleManifest(
                format_version=BUNDLE_FORMAT_VERSION, agent=agent, state_dim=int(state_dim),
                dim=int(dim), k=int(k), num_queries=num_queries, m=int(m),
                num_items=int(num_items), neighbours_per_query=neighbours_per_query,
                normalization=dict(normalization or {}), opset=int(opset),
                catalog_sha256=catalog_sha256, run=run, exported_at=exported_at,
                policy_version=_files_digest(tmp / ACTOR_FILE, tmp / SELECTION_FILE),
                index_version=index_version,
                representations_sha256=sha256_arrays(item_ids, representations),
                files=part_hashes(tmp), index=index_info, run_id=run_id,
                parity_max_abs_diff=parity, flair_rec_version=__version__,
                id_type="int64" if item_keys is None else "string",
                catalog_options=dict(catalog_options or {}))
            atomic_write_json(tmp / MANIFEST_FILE, manifest.to_dict())
    return out_dir


def _checked_items(item_ids: np.ndarray, representations: np.ndarray,
                   item_keys: np.ndarray | None, opset: int) -> tuple[np.ndarray, np.ndarray]:
    """The item table as contiguous int64 ids ``(N,)`` and float32 representations
    ``(N, D)``; BundleError for mismatched shapes, repeated ids, keys of another count or
    an opset too old."""
    item_ids = np.ascontiguousarray(item_ids, dtype=np.int64)
    representations = np.ascontiguousarray(representations, dtype=np.float32)
    if representations.ndim != 2 or item_ids.shape != (representations.shape[0],):
        raise BundleError(f"item_ids {item_ids.shape} / representations {representations.shape}:"
                          f" expected (N,) and (N, D)")
    if len(np.unique(item_ids)) != len(item_ids):
        raise BundleError("item_ids: not unique")
    if item_keys is not None and len(item_keys) != len(item_ids):
        raise BundleError(f"item_keys: {len(item_keys)} keys for {len(item_ids)} items")
    if opset < 17:
        raise BundleError(f"opset {opset}: bundles need opset >= 17")
    return item_ids, representations


def _num_queries(retrieval: Any, *, state_dim: int, dim: int, k: int, m: int) -> int:
    """The queries q the retrieval module emits per state (a probe of 2 states); BundleError
    when its output is not ``(2, q, dim)``, k is not a multiple of q or m is not in 1..k."""
    import torch

    with torch.no_grad():
        probe = retrieval(torch.zeros(2, state_dim))
    if probe.ndim != 3 or probe.shape[0] != 2 or probe.shape[2] != dim:
        raise BundleError(f"retrieval module returns {tuple(probe.shape)} for 2 states, "
                          f"expected (2, q, {dim})")
    num_queries = int(probe.shape[1])
    if k % num_queries:
        raise BundleError(f"k={k} is not a multiple of the actor's {num_queries} queries")
    if not 1 <= m <= k:
        raise BundleError(f"m={m}: slate size must be in 1..k={k}")
    return num_queries


def write_item_parts(directory: Path, index: Any, item_ids: np.ndarray,
                     representations: np.ndarray, item_keys: np.ndarray | None) -> str:
    """Write the item side of a bundle (``index.faiss``, ``item_ids.npy``,
    ``representations.npy``, ``item_keys.parquet`` of a string-id catalog) into
    ``directory``; returns its ``index_version``."""
    import faiss

    faiss.write_index(index, str(directory / INDEX_FILE))
    np.save(directory / ITEM_IDS_FILE, item_ids)
    np.save(directory / REPRESENTATIONS_FILE, representations)
    id_files = [directory / INDEX_FILE, directory / ITEM_IDS_FILE]
    if item_keys is not None:
        write_item_keys(directory / ITEM_KEYS_FILE, [str(key) for key in item_keys])
        id_files.append(directory / ITEM_KEYS_FILE)
    return _files_digest(*id_files)


def part_hashes(directory: Path) -> dict[str, str]:
    """The manifest's ``files``: sha256 of every bundle file in ``directory`` but the manifest."""
    return {name: sha256_file(directory / name) for name in (*BUNDLE_FILES, ITEM_KEYS_FILE)
            if name != MANIFEST_FILE and (directory / name).is_file()}


def _export_onnx(retrieval, selection, directory: Path, *, state_dim: int, k: int, dim: int,
                 opset: int) -> None:
    import onnx
    import torch

    state = torch.randn(2, state_dim)
    items = torch.randn(2, k, dim)
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of dynamo (needs onnxscript).
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(
                retrieval, (state,), str(directory / ACTOR_FILE), input_names=["state"],
                output_names=["queries"], opset_version=opset, dynamo=False,
                dynamic_axes={"state": {0: "batch"}, "queries": {0: "batch"}},
            )
            torch.onnx.export(
                selection, (state, items), str(directory / SELECTION_FILE),
                input_names=["state", "items"], output_names=["scores"], opset_version=opset,
                dynamo=False,
                dynamic_axes={"state": {0: "batch"}, "items": {0: "batch", 1: "n"},
                              "scores": {0: "batch", 1: "n"}},
            )
        except OSError:
            raise  # a write that failed (a full disk): write_bundle names the file
        except Exception as exc:  # torch raises many types; report in one line
            raise BundleError(f"ONNX export failed: {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''}") from exc
    feeds = {ACTOR_FILE: {"state": state.numpy()},
             SELECTION_FILE: {"state": state.numpy(), "items": items.numpy()}}
    for name in (ACTOR_FILE, SELECTION_FILE):
        _drop_empty_concat_operands(directory / name, feeds[name])
        try:
            onnx.checker.check_model(str(directory / name), full_check=True)
        except onnx.checker.ValidationError as exc:
            raise BundleError(f"{name}: onnx.checker rejects the graph: "
                              f"{str(exc).splitlines()[0]}") from exc


ONNX_METADATA_PREFIX = "flair_rec."
GRAPH_DOCS = {
    ACTOR_FILE: "flair-rec retrieval actor: state (B, state_dim) float32 -> queries "
                "(B, num_queries, dim) float32; each query's neighbours_per_query nearest "
                "items (L2, in the normalised representation space) are the candidates.",
    SELECTION_FILE: "flair-rec selection Q: state (B, state_dim), items (B, n, dim) float32 -> "
                    "scores (B, n); the slate is the m best-scored candidates.",
}


def _add_metadata(directory: Path, fields: dict[str, Any]) -> None:
    """Describe both graphs inside the ONNX files, for runtimes that never see the manifest:
    ``producer_name`` / ``producer_version``, a ``doc_string`` and ``metadata_props``
    ``flair_rec.<field>`` (JSON for objects, text otherwise; ``flair_rec.graph`` names the
    graph). The manifest's ``policy_version`` is a hash of these files, so it cannot be in
    them: ``flair_rec.run_id`` and ``flair_rec.exported_at`` identify the model. ONNX's own
    ``model_version`` (an integer) is the export time in seconds since the epoch, so a later
    export has a larger one; the graphs are named ``flair_rec_actor`` /
    ``flair_rec_selection``."""
    import onnx

    exported = _dt.datetime.fromisoformat(str(fields["exported_at"]))
    for name in (ACTOR_FILE, SELECTION_FILE):
        model = onnx.load(str(directory / name))
        model.producer_name, model.producer_version = "flair-rec", __version__
        model.model_version = int(exported.timestamp())
        model.graph.name = "flair_rec_" + name.removesuffix(".onnx")
        model.doc_string = GRAPH_DOCS[name]
        values = {"graph": name.removesuffix(".onnx"), "flair_rec_version": __version__,
                  **fields}
        del model.metadata_props[:]
        for key, value in values.items():
            entry = model.metadata_props.add()
            entry.key = ONNX_METADATA_PREFIX + key
            entry.value = json.dumps(value) if isinstance(value, dict | list) else str(value)
        onnx.save(model, str(directory / name))


def _drop_empty_concat_operands(path: Path, feeds: dict[str, np.ndarray]) -> None:
    """Remove zero-size operands of ``Concat`` nodes (e.g. the zero-width list summary of an
    identity list encoder, ``expand(-1, 0)``).

    onnxruntime 1.32 sizes ``Expand`` to a zero-width shape as width 1, so such a Concat
    fails at run time ("Shape mismatch attempting to re-use buffer"). The operands' sizes
    come from onnx's reference evaluator on the export inputs; dropping an empty operand
    does not change the Concat's value.
    """
    import onnx
    from onnx.reference import ReferenceEvaluator

    model = onnx.load(str(path))
    concats = [node for node in model.graph.node if node.op_type == "Concat"]
    names = sorted({name for node in concats for name in node.input})
    if not names:
        return
    # Only the operands' shapes matter here; the reference evaluator's float
    # overflow in saturated sigmoids (random export inputs) is harmless noise.
    with np.errstate(over="ignore", invalid="ignore"):
        values = ReferenceEvaluator(model).run(names, feeds)
    empty = {name for name, value in zip(names, values, strict=True) if value.size == 0}
    changed = False
    for node in concats:
        keep = [name for name in node.input if name not in empty]
        if keep and len(keep) < len(node.input):
            del node.input[:]
            node.input.extend(keep)
            changed = True
    if changed:
        onnx.save(model, str(path))


def _check_parity(retrieval, selection, directory: Path, *, state_dim: int, k: int,
                  representations: np.ndarray, seed: int,
                  num_states: int = PARITY_STATES) -> float:
    """Max |onnxruntime - torch| over random states at batch 1 and batch ``num_states``."""
    import onnxruntime as ort
    import torch


    rng = np.random.default_rng(seed)
    states = rng.standard_normal((num_states, state_dim)).astype(np.float32)
    picks = rng.integers(0, len(representations), size=(num_states, k))
    items = representations[picks]  # (B, k, D) real item representations
    options = onnx_session_options(1)
    actor = ort.InferenceSession(str(directory / ACTOR_FILE), options,
                                 providers=["CPUExecutionProvider"])
    scorer = ort.InferenceSession(str(directory / SELECTION_FILE), options,
                                  providers=["CPUExecutionProvider"])
    worst = 0.0
    with torch.no_grad():
        for lo, hi in [(i, i + 1) for i in range(8)] + [(0, num_states)]:
            s, it = states[lo:hi], items[lo:hi]
            want_q = retrieval(torch.from_numpy(s)).numpy()
            got_q = actor.run(None, {"state": s})[0]
            want_s = selection(torch.from_numpy(s), torch.from_numpy(it)).numpy()
            got_s = scorer.run(None, {"state": s, "items": it})[0]
            if got_q.shape != want_q.shape or got_s.shape != want_s.shape:
                raise BundleError(f"onnxruntime output shapes {got_q.shape}/{got_s.shape} differ "
                                  f"from torch {want_q.shape}/{want_s.shape}")
            worst = max(worst, float(np.abs(got_q - want_q).max()),
                        float(np.abs(got_s - want_s).max()))
    if not worst <= PARITY_TOLERANCE:
        raise BundleError(f"onnxruntime differs from torch by {worst:.3g} (max abs) on random "
                          f"states, tolerance {PARITY_TOLERANCE:g}")
    return worst


def build_index(representations: np.ndarray, item_ids: np.ndarray, *, kind: str = "auto",
                hnsw_m: int | None = None, ef_construction: int | None = None,
                ef_search: int | None = None, nlist: int | None = None,
                nprobe: int | None = None, seed: int = 0) -> tuple[Any, dict[str, Any]]:
    """A bundle's faiss L2 index over ``representations`` whose ids are ``item_ids``.

    Built by :meth:`flair_rec.catalog.ItemIndex.build` (the package's one index builder and
    its one ``auto`` rule) with ``id_map=True``, so faiss returns item ids and
    ``flair-rec bundle update`` can remove items by id. Unset parameters take the
    catalog's defaults (``HNSW_DEFAULTS``, ``default_ivf_nlist`` / ``default_ivf_nprobe``).
    Returns the index and its description for the manifest.
    """
    kind = resolve_index_kind(kind, len(representations))
    given = {"hnsw": {"M": hnsw_m, "efConstruction": ef_construction, "efSearch": ef_search},
             "ivf": {"nlist": nlist, "nprobe": nprobe}}.get(kind, {})
    if kind not in ("flat", "hnsw", "ivf"):
        raise BundleError(f"index kind {kind!r}: expected auto, flat, hnsw or ivf")
    try:
        built = ItemIndex.build(representations, item_ids=item_ids, kind=kind, seed=seed,
                                id_map=True,
                                **{name: v for name, v in given.items() if v is not None})
    except UsageError as exc:
        raise BundleError(str(exc)) from None
    return built.index, {"kind": built.kind, "metric": built.metric, **built.params}


def describe_index(index: Any) -> dict[str, Any]:
    """Manifest description of a prebuilt faiss index (kind, metric, efSearch / nprobe)."""
    import faiss

    inner = faiss.downcast_index(index.index) if hasattr(index, "id_map") else index
    info: dict[str, Any] = {"kind": type(inner).__name__, "metric":
                            "ip" if index.metric_type == faiss.METRIC_INNER_PRODUCT else "l2"}
    if hasattr(inner, "hnsw"):
        info.update(kind="hnsw", M=int(inner.hnsw.nb_neighbors(1)),
                    efConstruction=int(inner.hnsw.efConstruction),
                    efSearch=int(inner.hnsw.efSearch))
    elif isinstance(inner, faiss.IndexFlat):
        info["kind"] = "flat"
    elif isinstance(inner, faiss.IndexIVF):
        info.update(kind="ivf", nlist=int(inner.nlist), nprobe=int(inner.nprobe))
    return info


def _check_index(index: Any, item_ids: np.ndarray, representations: np.ndarray) -> None:
    """The index must hold the N items and return item ids (spot-checked on a few items)."""
    if index.ntotal != len(item_ids) or index.d != representations.shape[1]:
        raise BundleError(f"index holds {index.ntotal} vectors of dimension {index.d}, expected "
                          f"{len(item_ids)} of dimension {representations.shape[1]}")
    probe = np.linspace(0, len(item_ids) - 1, num=min(8, len(item_ids))).astype(np.int64)
    _, found = index.search(representations[probe], 1)
    known = np.isin(found[:, 0], item_ids)
    if not known.all():
        raise BundleError(f"index returns id {int(found[~known][0, 0])}, which is not an item id")


def _check_finite_weights(run: str, **modules: Any) -> None:
    """Refuse a policy whose weights (parameters or buffers) hold NaN or infinity: its
    graphs would pass the parity check (NaN everywhere on both sides) and serve null
    scores."""
    import torch

    for what, module in modules.items():
        for name, tensor in module.state_dict().items():
            if tensor.is_floating_point() and not torch.isfinite(tensor).all():
                bad = int((~torch.isfinite(tensor)).sum())
                raise BundleError(f"{run or 'the policy'}: the {what} network's weight {name!r} "
                                  f"holds {bad} non-finite value(s) (NaN or infinity: the "
                                  f"training diverged); refusing to export it")


def _files_digest(*paths: Path) -> str:
    """Short content version of a bundle's files: 16 hex digits of their SHA-256."""
    return sha256_files(*paths)[:16]
