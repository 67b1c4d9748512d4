"""A checkpoint already exported for the fast backends, found again without torch.

Loading a checkpoint needs torch (``torch.load``, building the network, hashing its weights for the export
cache): 3-6 s on a small loaded CPU before the first frame, every time the inference node restarts. After the
first load of a checkpoint file, its *prepared entry* records what a fast backend needs from it, keyed by the
SHA-256 of the checkpoint file's bytes:

* the export directory (``onnx/<config>-<key>/`` beside it, its graphs checked by size and SHA-256),
* the config, the policy betas (and where they came from) and the training metadata.

A later :meth:`deepipc.inference.Predictor.load` of the same file with a fast backend reads the entry and starts the
runtime on those graphs (OpenVINO then loads its compiled blob from ``CACHE_DIR``): no torch import at all. A
changed checkpoint has another hash, so another entry; a different torch or export code version makes another
key. Entries are written atomically (a temporary file renamed into place); one that is missing, unreadable,
for other bytes, or whose graphs are missing or cut short is reported in the log and ignored, and the slow path
writes a fresh one. Nothing here can make a start fail that the slow path would not.

Entries live under ``<cache dir>/prepared/<key>.json`` (``$DEEPIPC_CACHE_DIR`` or ``~/.cache/deepipc``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from atomic_file import write_file_atomic

from .config import DeepIPCConfig
from .control import PolicyWeights
from .runtime import EXPORT_VERSION, ONNX_OPSET, CacheEntryError, ExportedGraphs, default_cache_dir, file_sha256

log = logging.getLogger(__name__)
PREPARED_FORMAT = "deepipc-prepared-1"


@dataclass(frozen=True)
class PreparedModel:
    checkpoint: Path
    checkpoint_sha256: str
    config: DeepIPCConfig
    graphs: ExportedGraphs
    policy_weights: PolicyWeights
    policy_weights_origin: str
    metadata: dict[str, Any]


def _torch_version() -> str:
    """torch's version without importing it (the export made with it is only valid for it)."""
    try:
        return importlib_metadata.version("torch")
    except importlib_metadata.PackageNotFoundError:
        return "none"


def entry_path(checkpoint_sha256: str, cache_dir: str | os.PathLike | None = None) -> Path:
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    key = hashlib.sha256(f"{PREPARED_FORMAT}|{checkpoint_sha256}|{EXPORT_VERSION}|opset {ONNX_OPSET}|"
                         f"torch {_torch_version()}".encode()).hexdigest()[:32]
    return root / "prepared" / f"{key}.json"


def lookup(checkpoint: str | os.PathLike, cache_dir: str | os.PathLike | None = None,
           checkpoint_sha256: str | None = None) -> PreparedModel | None:
    """The prepared entry of this checkpoint file, or None (the reason is logged) when there is no usable one."""
    path = Path(checkpoint)
    sha = checkpoint_sha256 or file_sha256(path)
    entry = entry_path(sha, cache_dir)
    if not entry.is_file():
        log.info("no prepared entry for %s yet (%s): loading it with torch", path, entry.name)
        return None
    try:
        data = json.loads(entry.read_text())
        if data.get("format") != PREPARED_FORMAT or data.get("checkpoint_sha256") != sha:
            raise CacheEntryError(f"it is for other bytes or another format ({data.get('format')!r})")
        graphs = ExportedGraphs.at(entry.parent.parent / "onnx" / data["export"])
        graphs.check()
        config = DeepIPCConfig.from_dict(data["config"])
        weights = PolicyWeights(**data["policy_weights"])
        prepared = PreparedModel(path, sha, config, graphs, weights, str(data["policy_weights_origin"]),
                                 dict(data.get("metadata") or {}))
    except (OSError, ValueError, KeyError, TypeError) as e:  # JSONDecodeError and CacheEntryError are ValueErrors
        log.warning("prepared entry %s for %s is not usable (%s): loading the checkpoint with torch", entry, path,
                    e)
        return None
    return prepared


def save(checkpoint: str | os.PathLike, checkpoint_sha256: str, config: DeepIPCConfig, graphs: ExportedGraphs,
         policy_weights: PolicyWeights, policy_weights_origin: str, metadata: dict[str, Any],
         cache_dir: str | os.PathLike | None = None) -> Path | None:
    """Writes the entry atomically; returns its path, or None when it could not be written (logged: a read-only
    cache only costs the next start its speed)."""
    entry = entry_path(checkpoint_sha256, cache_dir)
    data = {"format": PREPARED_FORMAT, "checkpoint": str(checkpoint), "checkpoint_sha256": checkpoint_sha256,
            "export": graphs.directory.name, "config": config.to_dict(), "policy_weights": policy_weights.to_dict(),
            "policy_weights_origin": policy_weights_origin, "metadata": metadata}
    try:
        if graphs.directory.parent != entry.parent.parent / "onnx":
            raise CacheEntryError(f"the export {graphs.directory} is not in this cache ({entry.parent.parent})")
        write_file_atomic(entry, lambda f: json.dump(data, f, indent=1, sort_keys=True))
    except (OSError, ValueError, TypeError) as e:
        log.warning("could not write the prepared entry %s (%s): the next start loads with torch again", entry, e)
        return None
    return entry
