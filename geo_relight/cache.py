"""Edit-independent arrays of a scene bundle, cached in its ``cache/`` folder (issue 19).

Every ``relight`` of a saved bundle needs results that do not depend on the
edit: the denoised reflectance (two NL-means passes, about 1 s at 640x480),
the filled normals and their SH basis (0.3-0.8 s with the ``scipy.ndimage``
import), the shadow caster's mesh (points of the filled depth, triangles
without the room shell: 0.4-0.9 s) and the cast-shadow visibility of each
light geometry (its rays, 1-3 s). :class:`ArrayCache` keeps them between processes, in
the bundle itself, so a script that relights one bundle many times pays for
them once.

Each entry is one file ``cache/<name>.npz`` holding the array and the JSON
key it was computed for (the settings of the computation and a digest of its
inputs, :func:`digest`). :meth:`ArrayCache.load` returns the array only when
the stored key equals the asked one, so a stale entry (other settings, an
edited bundle array) is never used: it is recomputed and replaced. Files are
written atomically (:func:`geo_relight.outputs.atomic_file`), only inside the
bundle's ``cache/`` folder, and a bundle that cannot be written (read-only)
simply is not cached. At most :data:`MAX_ENTRIES` entries are kept (least
recently used removed first). Deleting ``cache/`` is always safe.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path

import numpy as np

__all__ = ["ArrayCache", "digest", "CACHE_DIR"]

#: The cache folder inside a bundle.
CACHE_DIR = "cache"

#: Most entries a bundle's cache keeps (the least recently used go first): one visibility of a
#: 640x480 frame is 1.2 MB, so a script trying many lights does not grow the bundle without bound.
MAX_ENTRIES = 64

_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def digest(*arrays) -> str:
    """Hex BLAKE2b digest of arrays' dtypes, shapes and bytes (about 10 ms for 5 MB)."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape};".encode())
        h.update(a.data)
    return h.hexdigest()


def _key_text(key: dict) -> str:
    return json.dumps(key, sort_keys=True, separators=(",", ":"))


class ArrayCache:
    """Keyed arrays in ``BUNDLE/cache/<name>.npz``.

    Parameters
    ----------
    bundle : path-like
        The bundle folder (it must hold ``scene.json``: a cache is never
        written anywhere else).
    max_entries : int
        Entries kept; on a store beyond it the least recently used
        (by modification time, which :meth:`load` refreshes) are removed.
    """

    def __init__(self, bundle, *, max_entries: int = MAX_ENTRIES):
        if int(max_entries) != max_entries or max_entries < 1:
            raise ValueError(f"max_entries must be an integer >= 1, got {max_entries!r}")
        self.max_entries = int(max_entries)
        b = Path(bundle)
        if not (b / "scene.json").is_file():
            raise ValueError(f"cache: {b} is not a geo_relight scene bundle (no scene.json)")
        self.folder = b / CACHE_DIR
        self.hits = 0
        self.writes = 0

    def path(self, name: str) -> Path:
        if not _NAME.match(name):
            raise ValueError(f"cache entry name must be letters, digits, '_', '-', '.', got {name!r}")
        return self.folder / f"{name}.npz"

    def load(self, name: str, key: dict) -> np.ndarray | None:
        """The array stored under ``name`` for exactly ``key``, else None (missing, stale or unreadable)."""
        p = self.path(name)
        if not p.is_file():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["key"]) != _key_text(key):
                    return None
                arr = z["array"]
        except (OSError, ValueError, KeyError, EOFError):  # a damaged entry is recomputed, then replaced
            return None
        self.hits += 1
        try:
            os.utime(p)  # recently used: pruned last
        except OSError:
            pass
        return arr

    def store(self, name: str, key: dict, array: np.ndarray) -> bool:
        """Write ``array`` under ``name`` for ``key`` (atomically); False if the bundle cannot be written."""
        from .outputs import atomic_file

        p = self.path(name)

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                np.savez(f, array=np.asarray(array), key=np.array(_key_text(key)))

        try:
            self.folder.mkdir(exist_ok=True)
            atomic_file(p, write, overwrite=True)
        except (OSError, ValueError):  # read-only bundle, full disk: relight on without the cache
            return False
        self.writes += 1
        self._prune()
        return True

    def _prune(self) -> None:
        """Remove the least recently used entries beyond :attr:`max_entries` (only ``*.npz`` of this folder)."""
        try:
            entries = [(e.stat().st_mtime, e) for e in self.folder.iterdir()
                       if e.is_file() and e.suffix == ".npz" and _NAME.match(e.stem)]
        except OSError:
            return
        entries.sort(key=lambda t: t[0])
        for _, e in entries[: max(0, len(entries) - self.max_entries)]:
            try:
                e.unlink()
            except OSError:
                pass
