"""An on-disk cache of job results (features per scan, matches and registrations per pair), so that a re-run, an
interrupted run or an incremental run (old scans plus new ones) recomputes only what it has not computed yet.

Keys are SHA-256 digests of everything a job's result depends on: the scan's points (and normals) by content, the
settings that change the result, and :data:`CACHE_VERSION`; a pair's key is built from its two scans' feature keys.
Entries are pickles written to a temporary name and renamed, so an interrupted run never leaves a half-written
entry. Only point a cache at a folder you trust: loading a pickle runs code.
"""

from __future__ import annotations

import hashlib
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["JobCache", "CACHE_VERSION", "digest"]

CACHE_VERSION = 5  # 2: a scan is keyed by the SHA-1 of its points (mdgd_pyg.io.sources.content_digest); 3: the
# pairwise ICP matches at most ICP_MAX_POINTS source points; 4: features keep their viewpoint and registrations
# their free-space violation; 5: the pairwise ICP stops at ICP_RELATIVE (its inlier gate is in the pair's key)


def digest(*parts: Any) -> str:
    """SHA-256 hex digest of ``parts`` (arrays by dtype, shape and bytes; the rest by ``repr``)."""
    h = hashlib.sha256(f"mdgd-job-cache/{CACHE_VERSION}".encode())
    for p in parts:
        if isinstance(p, np.ndarray):
            a = np.ascontiguousarray(p)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(p).encode())
        h.update(b"\0")
    return h.hexdigest()


class JobCache:
    """Job results under ``root/<kind>/<key[:2]>/<key>.pkl``; ``hits`` and ``misses`` count lookups."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.hits = 0
        self.misses = 0

    def _path(self, kind: str, key: str) -> Path:
        return self.root / kind / key[:2] / f"{key}.pkl"

    def get(self, kind: str, key: str) -> Any | None:
        """The stored result, or ``None`` (also for an unreadable entry, which is then recomputed)."""
        path = self._path(kind, key)
        try:
            with open(path, "rb") as f:
                out = pickle.load(f)
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ImportError):
            self.misses += 1
            return None
        self.hits += 1
        return out

    def put(self, kind: str, key: str, value: Any) -> None:
        path = self._path(kind, key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)

    def __repr__(self) -> str:
        return f"JobCache({str(self.root)!r}, hits={self.hits}, misses={self.misses})"
