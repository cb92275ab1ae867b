"""``cola-etl validate DIR``: every shard against its manifest and the schema; a list of what is wrong."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from cola_etl.schema.contract import (
    SCHEMA_VERSION,
    point_schema,
    read_file_metadata,
    scan_schema,
    schema_fingerprint,
)

from .writer import sha256_file

ALLOWED_COARSE = np.array(list(range(7)) + [255])


def _check_metadata(path: Path, dataset: str, problems: list[str]) -> dict | None:
    meta = read_file_metadata(pq.read_schema(path).metadata)
    if meta is None:
        problems.append(f"{path}: no 'cola' key-value metadata")
        return None
    if meta.get("schema_version") != SCHEMA_VERSION or meta.get("schema_fingerprint") != schema_fingerprint():
        problems.append(f"{path}: schema {meta.get('schema_version')}/{meta.get('schema_fingerprint')}, "
                        f"expected {SCHEMA_VERSION}/{schema_fingerprint()}")
    if meta.get("dataset") != dataset:
        problems.append(f"{path}: metadata names dataset {meta.get('dataset')!r}, expected {dataset!r}")
    return meta


def _check_columns(path: Path, expected, problems: list[str]) -> None:
    found = pq.read_schema(path)
    for field in expected:
        if field.name not in found.names:
            problems.append(f"{path}: missing column {field.name!r}")
        elif not found.field(field.name).type.equals(field.type):
            problems.append(f"{path}: column {field.name!r} is {found.field(field.name).type}, "
                            f"expected {field.type}")


def _check_task(root: Path, dataset: str, task: dict, label_table: dict[int, int], problems: list[str]) -> None:
    points_path, scans_path = root / task["points_file"], root / task["scans_file"]
    for path, key in ((points_path, "points_sha256"), (scans_path, "scans_sha256")):
        if not path.is_file():
            problems.append(f"{path}: listed in the manifest but missing")
            return
        if sha256_file(path) != task[key]:
            problems.append(f"{path}: checksum differs from the manifest (file altered or corrupt)")
            return
    for path, schema in ((points_path, point_schema()), (scans_path, scan_schema())):
        _check_metadata(path, dataset, problems)
        _check_columns(path, schema, problems)
    points = pq.ParquetFile(points_path)
    scans = pq.read_table(scans_path)
    if points.metadata.num_row_groups != task["n_scans"] or scans.num_rows != task["n_scans"]:
        problems.append(f"{points_path}: {points.metadata.num_row_groups} row groups and {scans.num_rows} "
                        f"index rows for {task['n_scans']} scans in the manifest")
        return
    sizes = np.array([points.metadata.row_group(i).num_rows for i in range(points.metadata.num_row_groups)])
    if not np.array_equal(sizes, scans.column("n_points").to_numpy()):
        problems.append(f"{scans_path}: n_points disagree with the row groups of {points_path.name}")
    if not np.array_equal(scans.column("row_group").to_numpy(), np.arange(task["n_scans"])):
        problems.append(f"{scans_path}: row_group column is not 0..{task['n_scans'] - 1}")
    if int(sizes.sum()) != task["n_points"]:
        problems.append(f"{points_path}: {int(sizes.sum())} points, manifest says {task['n_points']}")
    ids = np.array(sorted(label_table), dtype=np.int64)
    coarse_of = np.array([label_table[i] for i in ids], dtype=np.int64)
    for batch in points.iter_batches(columns=["label", "coarse"], batch_size=1 << 20):
        label = batch.column(0).to_numpy()
        coarse = batch.column(1).to_numpy()
        pos = np.clip(np.searchsorted(ids, label), 0, max(len(ids) - 1, 0))
        unknown = ids[pos] != label if len(ids) else np.ones(len(label), bool)
        if unknown.any():
            problems.append(f"{points_path}: label ids outside the label map: "
                            f"{sorted(set(label[unknown].tolist()))[:20]}")
            break
        if not np.isin(coarse, ALLOWED_COARSE).all():
            problems.append(f"{points_path}: coarse values outside 0-6 and 255")
            break
        if not np.array_equal(coarse_of[pos], coarse):
            problems.append(f"{points_path}: coarse labels disagree with the label map for their fine labels")
            break


def validate(root: str | Path) -> list[str]:
    """Every problem found (empty = valid)."""
    root = Path(root)
    problems: list[str] = []
    manifests = root / "manifests"
    points_root = root / "points"
    if not points_root.is_dir() or not manifests.is_dir():
        return [f"{root}: not a cola-etl build (needs points/ and manifests/)"]
    partitions = {p.name.removeprefix("dataset="): p for p in points_root.iterdir() if p.is_dir()}
    for dataset, folder in sorted(partitions.items()):
        manifest_path = manifests / f"{dataset}.json"
        if not manifest_path.is_file():
            problems.append(f"{folder}: no manifest {manifest_path.name}")
            continue
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("schema_fingerprint") != schema_fingerprint():
            problems.append(f"{manifest_path}: written for schema {manifest.get('schema_fingerprint')}, "
                            f"expected {schema_fingerprint()}")
        label_table = {int(k): int(v) for k, v in manifest["label_table_cola7"].items()}
        listed = set()
        for task in manifest["tasks"]:
            listed |= {task["points_file"], task["scans_file"]}
            _check_task(root, dataset, task, label_table, problems)
        for kind in ("points", "scans"):
            for part in sorted((root / kind / f"dataset={dataset}").rglob("*.parquet")):
                relative = part.relative_to(root).as_posix()
                if relative not in listed:
                    problems.append(f"{part}: not listed in {manifest_path.name} (stray or duplicate shard)")
    if not partitions:
        problems.append(f"{points_root}: holds no dataset")
    return problems
