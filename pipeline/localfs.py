"""The few filesystem calls ``validate`` and ``stats`` make, for a local folder, without fsspec.

fsspec (the ``s3`` extra) is only needed for object stores; a local build is read through this, so a
base install can validate and summarise its own builds. The methods mirror fsspec's ``AbstractFileSystem``
ones of the same name (paths are plain strings, ``glob`` accepts ``**``, results are sorted).
"""

from __future__ import annotations

import glob as _glob
import os


class LocalFileSystem:
    """A local directory tree with the fsspec call signatures used by storage.py's callers."""

    protocol = "file"

    def open(self, path: str, mode: str = "rb"):
        return open(path, mode)  # noqa: SIM115 - the caller closes it (``with fs.open(...)``)

    def exists(self, path: str) -> bool:
        return os.path.exists(path)

    def isdir(self, path: str) -> bool:
        return os.path.isdir(path)

    def isfile(self, path: str) -> bool:
        return os.path.isfile(path)

    def glob(self, pattern: str) -> list[str]:
        return sorted(_glob.glob(pattern, recursive=True))

    def ls(self, path: str, detail: bool = False) -> list[str]:
        return sorted(os.path.join(path, name) for name in os.listdir(path))

    def invalidate_cache(self, path: str | None = None) -> None:
        """Nothing is cached locally (fsspec caches listings of object stores)."""
