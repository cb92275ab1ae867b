"""A memory-mapped training cache of a build: raw ``.npy`` columns written from the Parquet shards.

Why: a Parquet row-group read decodes every column page (1.7 ms for a 120k-point scan's five columns,
docs/benchmarks.md), so the loader reads slower than ``np.fromfile`` of the raw KITTI files. The cache
holds, per dataset, the points of every scan back to back in the index's order as plain arrays:

    <cache>/<dataset>/<fingerprint>/xyzi.npy      (N, 4) float32   16 B a point
                                   /coarse.npy    (N,)   uint8      1 B a point (cola7 / cola5)
                                   /label.npy     (N,)   int32      4 B a point (fine ids: other sets)
                                   /scans.npz     file id, row group and first point of each scan
                                   /meta.json     format, fingerprint, columns present (written last)

so a scan is one slice of a memory map: a memcpy from the page cache, no decode. The shards stay the
source of truth: the fingerprint is a SHA-256 over the dataset's manifest and every scan's (file, row
group, point count, checksum) in the scan index, so a rebuilt or changed shard gives a new fingerprint
and the old cache is never read (it is deleted when the new one is written). Every file is written
under a temporary name and renamed into place, ``meta.json`` last, so a killed write leaves no cache
that looks complete. Extra disk: 17 B a point for COLA-7 training (21 with fine ids), beside the
shards' ~9.6.

One command: ``python -m cola_etl.training.cache BUILD [--label-set cola7] [--cache DIR]``; or
automatic: ``ColaDataset(build, cache=True)`` writes what is missing in the main process before any
worker starts. Reads that check scan checksums (``verify``) or need extra point columns go to the
Parquet shards, since the checksum is defined over the Parquet columns.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from cola_etl.schema.errors import BadInputError, ConfigError

from .index import ScanIndex, Store, read_index

CACHE_FORMAT = "cola-etl/training-cache/1"
CACHE_FOLDER = "training_cache"
COLUMN_DTYPES = {"xyzi": np.dtype("<f4"), "coarse": np.dtype("u1"), "label": np.dtype("<i4")}
COLUMN_WIDTH = {"xyzi": 4, "coarse": 1, "label": 1}


def default_cache_dir(store: Store) -> Path:
    if store.url:
        raise ConfigError(f"{store.root} is a URL: give the training cache a local folder (cache='/path')")
    return Path(store.root) / CACHE_FOLDER


def fingerprint(store: Store, index: ScanIndex) -> str:
    """SHA-256 (first 16 hex digits) over the dataset's manifest and its full scan index rows."""
    digest = hashlib.sha256(CACHE_FORMAT.encode())
    name = index.sources[0]
    digest.update((store.read_text(f"manifests/{name}.json") or "").encode())
    for values in (index.file, index.row_group, index.n_points, index.checksum):
        digest.update("\n".join(map(str, values)).encode())
    return digest.hexdigest()[:16]


def _write_npy(path: Path, shape: tuple[int, ...], dtype: np.dtype, chunks) -> None:
    """Write an .npy of ``shape`` from an iterable of arrays (streamed: memory stays one scan)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as handle:
        np.lib.format.write_array_header_2_0(handle, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                     "fortran_order": False, "shape": shape})
        for chunk in chunks:
            handle.write(np.ascontiguousarray(chunk, dtype=dtype).data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def _scan_columns(store: Store, index: ScanIndex, parquet_columns: list[str]):
    """Each scan of ``index`` (in order) as a pyarrow table of ``parquet_columns``."""
    for i in range(len(index)):
        relative, row_group = str(index.file[i]), int(index.row_group[i])
        try:
            table = store.parquet(relative).read_row_group(row_group, columns=parquet_columns, use_threads=False)
        except (OSError, pa.ArrowException) as exc:
            raise BadInputError(store.display(relative), f"row group {row_group}: {exc}") from exc
        if table.num_rows != index.n_points[i]:
            raise BadInputError(store.display(relative), f"row group {row_group} holds {table.num_rows} points, "
                                                         f"the scan index says {int(index.n_points[i])}")
        yield table


def build_dataset_cache(store: Store, name: str, columns: Sequence[str], cache_dir: Path) -> Path:
    """The cache folder of dataset ``name`` with at least ``columns`` (written where missing)."""
    from .dataset import _column

    unknown = sorted(set(columns) - set(COLUMN_DTYPES))
    if unknown:
        raise ConfigError(f"training cache columns are {', '.join(COLUMN_DTYPES)}, not {unknown}")
    index = read_index(store, [name])
    fp = fingerprint(store, index)
    folder = cache_dir / name / fp
    meta = _read_meta(folder)
    present = set(meta["columns"]) if meta else set()
    missing = [c for c in columns if c not in present]
    if not missing:
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    total = int(index.n_points.sum())
    files = sorted(set(map(str, index.file)))
    if meta is None:
        file_id = np.searchsorted(np.array(files, dtype=object), index.file.astype(object))
        tmp = folder / f".scans.{os.getpid()}.tmp.npz"
        np.savez(tmp, file_id=file_id.astype(np.int32), row_group=index.row_group,
                 start=np.concatenate([[0], np.cumsum(index.n_points)[:-1]]).astype(np.int64))
        os.replace(tmp, folder / "scans.npz")
    for column in missing:
        if column == "xyzi":
            parquet = ["x", "y", "z", "intensity"]

            def chunks(parquet=parquet):
                for table in _scan_columns(store, index, parquet):
                    yield np.column_stack([_column(table, c) for c in parquet])
        else:
            def chunks(column=column):
                for table in _scan_columns(store, index, [column]):
                    yield _column(table, column)
        shape = (total, 4) if column == "xyzi" else (total,)
        _write_npy(folder / f"{column}.npy", shape, COLUMN_DTYPES[column], chunks())
    record = {"format": CACHE_FORMAT, "dataset": name, "fingerprint": fp, "files": files, "scans": len(index),
              "points": total, "columns": sorted(present | set(missing))}
    tmp = folder / f".meta.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, folder / "meta.json")
    for stale in (cache_dir / name).iterdir():  # caches of earlier shard contents are never read again
        if stale.is_dir() and stale.name != fp:
            shutil.rmtree(stale, ignore_errors=True)
    return folder


def _read_meta(folder: Path) -> dict | None:
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return meta if meta.get("format") == CACHE_FORMAT else None


class TrainingCache:
    """Read access to the cache of the selected scans: ``points(i)`` and ``values(i)`` are memory-map
    slices of scan ``i`` of ``index`` (the selection, any splits). Opened lazily in each process."""

    def __init__(self, store: Store, index: ScanIndex, label_column: str, cache_dir: str | os.PathLike | None = None,
                 build: bool = True) -> None:
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir(store)
        self.label_column = label_column
        self.folders: list[Path] = []
        self.start = np.zeros(len(index), dtype=np.int64)
        for source, name in enumerate(index.sources):
            folder = build_dataset_cache(store, name, ["xyzi", label_column], self.cache_dir) if build else None
            if folder is None:
                folder = self.cache_dir / name / fingerprint(store, read_index(store, [name]))
                meta = _read_meta(folder)
                if meta is None or label_column not in meta["columns"]:
                    raise ConfigError(f"no current training cache of {name} with {label_column} in {self.cache_dir}: "
                                      "run python -m cola_etl.training.cache on the build")
            meta = _read_meta(folder)
            scans = np.load(folder / "scans.npz")
            files = np.array(meta["files"], dtype=object)
            mine = index.source == source
            wanted_file = np.searchsorted(files, index.file[mine].astype(object))
            # (file id, row group) -> the scan's first point, by one sort of the cache's keys
            keys = scans["file_id"].astype(np.int64) << 32 | scans["row_group"]
            order = np.argsort(keys)
            wanted = wanted_file.astype(np.int64) << 32 | index.row_group[mine]
            at = np.minimum(np.searchsorted(keys[order], wanted), keys.size - 1)
            if not np.array_equal(keys[order][at], wanted):
                raise BadInputError(str(folder), "the cache does not hold every selected scan (stale cache)")
            self.start[mine] = scans["start"][order][at]
            self.folders.append(folder)
        self._pid: int | None = None
        self._maps: list[tuple[np.ndarray, np.ndarray]] = []

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_pid"], state["_maps"] = None, []  # memory maps are reopened in each worker
        return state

    def _open(self) -> list[tuple[np.ndarray, np.ndarray]]:
        if self._pid != os.getpid():
            column = f"{self.label_column}.npy"
            try:
                self._maps = [(np.load(f / "xyzi.npy", mmap_mode="r"), np.load(f / column, mmap_mode="r"))
                              for f in self.folders]
            except FileNotFoundError as exc:
                raise ConfigError(f"the training cache {exc.filename} is gone: the shards changed and a newer "
                                  "cache replaced it; create the dataset again") from exc
            self._pid = os.getpid()
        return self._maps

    def read(self, i: int, source: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(xyzi (n, 4) float32, label column (n,)) of scan ``i``: views into the memory maps."""
        xyzi, values = self._open()[source]
        a = int(self.start[i])
        return xyzi[a:a + n], values[a:a + n]


def main(argv: list[str] | None = None) -> None:
    from .index import carried_label_maps
    from .labels import ReadLabels

    parser = argparse.ArgumentParser(prog="python -m cola_etl.training.cache",
                                     description="Write (or refresh) the memory-mapped training cache of a build.")
    parser.add_argument("build")
    parser.add_argument("--datasets", nargs="*", default=None)
    parser.add_argument("--label-set", default="cola7", help="decides the label column cached (default cola7)")
    parser.add_argument("--cache", default=None, help=f"cache folder (default BUILD/{CACHE_FOLDER})")
    args = parser.parse_args(argv)
    store = Store(args.build)
    index = read_index(store, args.datasets)
    labels = ReadLabels(args.label_set, index.sources, index.label_map_versions, where=store.root,
                        label_maps=carried_label_maps(store, index.sources))
    cache = TrainingCache(store, index, labels.column, args.cache)
    for folder in cache.folders:
        meta = _read_meta(folder)
        size = sum(p.stat().st_size for p in folder.iterdir() if p.suffix in (".npy", ".npz"))
        print(f"{folder}: {meta['scans']} scans, {meta['points']:,} points, columns {', '.join(meta['columns'])}, "
              f"{size / max(meta['points'], 1):.1f} B/point")


if __name__ == "__main__":
    main()
