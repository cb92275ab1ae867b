"""Where a build lives: a local folder or an object store URL (``s3://bucket/cola``), through fsspec.

Object stores have no rename, so a task that writes to one is staged: it runs into a local temporary
folder exactly as for a local build, and is then published by uploads in commit order (point part file,
scan part file, then the task record). A single PUT is atomic on S3, so a task's record exists only
after both its part files are complete: "committed iff the record exists" holds as it does locally.

S3 endpoints other than AWS (MinIO, moto, Ceph) are named by ``AWS_ENDPOINT_URL`` (or
``COLA_S3_ENDPOINT_URL``), credentials by the usual AWS variables or files.
"""

from __future__ import annotations

import os
from pathlib import Path

from cola_etl.schema.errors import MissingDependencyError


def is_remote(location: str | Path) -> bool:
    """A URL with a scheme other than ``file://`` (``s3://``, ``gs://``, ``memory://``...)."""
    text = str(location)
    return "://" in text and not text.startswith("file://")


def filesystem(location: str | Path):
    """``(fsspec filesystem, path inside it)`` for a local path or a URL."""
    text = str(location)
    if not is_remote(text):  # a local build needs no fsspec (the s3 extra): localfs has the calls used
        from .localfs import LocalFileSystem

        return LocalFileSystem(), str(Path(text.removeprefix("file://")).resolve())
    try:
        import fsspec
    except ImportError as exc:
        raise MissingDependencyError("fsspec", "s3", "reading or writing an object store") from exc
    options: dict = {}
    if text.startswith("s3://"):
        try:
            import s3fs  # noqa: F401
        except ImportError as exc:
            raise MissingDependencyError("s3fs", "s3", f"the object store {text}") from exc
        endpoint = os.environ.get("COLA_S3_ENDPOINT_URL") or os.environ.get("AWS_ENDPOINT_URL")
        if endpoint:
            options["client_kwargs"] = {"endpoint_url": endpoint}
        options["use_listings_cache"] = False  # the build lists what it has just written
    fs, path = fsspec.core.url_to_fs(text, **options)
    return fs, path.rstrip("/")


def arrow_filesystem(fs):
    """The fsspec filesystem as a pyarrow filesystem, for ``pyarrow.dataset`` reads."""
    from pyarrow.fs import FSSpecHandler, PyFileSystem

    return PyFileSystem(FSSpecHandler(fs))


def join(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *[p.strip("/") for p in parts if p]])


def read_text(fs, path: str) -> str | None:
    """The file's text, or None where it does not exist."""
    try:
        with fs.open(path, "rb") as handle:
            return handle.read().decode()
    except FileNotFoundError:
        return None


def write_text(fs, path: str, text: str) -> None:
    """One whole-object write (atomic on S3; local builds use writer.atomic_write_text instead)."""
    with fs.open(path, "wb") as handle:
        handle.write(text.encode())


def glob(fs, pattern: str) -> list[str]:
    fs.invalidate_cache()
    return sorted(fs.glob(pattern))


def publish_task(staging: str | Path, url: str, dataset: str, task: str) -> None:
    """Upload a task committed under ``staging`` to the build at ``url``: its point part file, its scan
    part file, and last its task record (which makes it committed there)."""
    from .writer import dataset_dir, task_record_path

    fs, base = filesystem(url)
    staging = Path(staging)
    name = f"part-{task}.parquet"
    files = [dataset_dir(staging, "points", dataset) / name, dataset_dir(staging, "scans", dataset) / name,
             task_record_path(staging, dataset, task)]
    for local in files:
        fs.put_file(str(local), join(base, local.relative_to(staging).as_posix()))
