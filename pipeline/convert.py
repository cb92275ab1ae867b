"""Convert one dataset into shards: discover -> plan tasks -> (read -> remap -> ring -> write) -> manifest.

A task is one chunk of one sequence's scans; it writes its own part files and commits atomically (see
writer.py), so a re-run after a crash redoes only the tasks that were not committed. Only the dataset
name, the source root, the options and scan references travel to a task: everything else (the converter
module, the label map) is rebuilt where the task runs, so tasks can run on any dask worker.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cola_etl.converters import get_converter
from cola_etl.converters.base import ConvertOptions, ScanRef, default_label_map
from cola_etl.schema.contract import SCHEMA_VERSION, schema_fingerprint
from cola_etl.schema.errors import BadInputError, BuildLockedError, ConfigError
from cola_etl.schema.labels import LabelMap

from .emulate import source_dataset, split_variant, variant_for_output
from .orchestrate import run_tasks
from .process import scan_columns
from .writer import PointBatch, TaskWriter, atomic_write_text, dataset_dir, task_record_path

DEFAULT_CHUNK_SCANS = 200


@dataclass
class Task:
    name: str
    refs: list


@dataclass
class TaskResult:
    task: str
    record: dict | None
    skipped: list[dict]
    resumed: bool = False
    seconds: float = 0.0


@dataclass
class RunReport:
    """What a conversion did: the run report printed by the CLI and returned to callers."""

    dataset: str
    out: str
    scans: int = 0
    points: int = 0
    tasks: int = 0
    tasks_resumed: int = 0
    skipped: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    coarse_hist: dict[str, int] = field(default_factory=dict)

    @property
    def points_per_second(self) -> float:
        return self.points / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> dict:
        return {**asdict(self), "points_per_second": self.points_per_second}


def _task_name(sequence: str, chunk: int) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", sequence).strip("_") or "seq"
    if safe != sequence:  # keep names unique when sanitising merges two sequence names
        safe = f"{safe}~{hashlib.sha1(sequence.encode()).hexdigest()[:6]}"
    return f"{safe}-{chunk:05d}"


def plan_tasks(refs: Sequence[ScanRef], chunk_scans: int = DEFAULT_CHUNK_SCANS) -> list[Task]:
    """Chunks of at most ``chunk_scans`` consecutive scans of one sequence, in discovery order."""
    by_sequence: dict[str, list] = {}
    for ref in refs:
        by_sequence.setdefault(ref.sequence, []).append(ref)
    tasks = []
    for sequence, seq_refs in by_sequence.items():
        for start in range(0, len(seq_refs), chunk_scans):
            chunk = seq_refs[start:start + chunk_scans]
            tasks.append(Task(_task_name(sequence, start // chunk_scans), chunk))
    return tasks


def extra_fields_of(converter) -> tuple:
    return tuple(getattr(converter, "EXTRA_COLUMNS", ()))


def run_task(dataset: str, root: str, out: str, task: Task, options: ConvertOptions,
             output_dataset: str | None = None) -> TaskResult:
    """Convert one task's scans into its part files and commit them (runs on any worker)."""
    started = time.perf_counter()
    converter = get_converter(split_variant(dataset)[0])
    label_map = default_label_map(converter, Path(root), options)
    name = output_dataset or dataset
    writer = TaskWriter(Path(out), name, task.name, label_map.label_map_version,
                        extra_fields_of(converter), facts={"converter": dataset})
    skipped: list[dict] = []
    try:
        for ref in task.refs:
            try:
                scan = converter.read(ref)
                scan = variant_for_output(name, scan)  # NAME@RECIPE: the emulated sensor variant
                columns, row = scan_columns(scan, label_map)
            except BadInputError as exc:
                if options.on_bad_scan != "skip":
                    raise
                skipped.append({"sequence": ref.sequence, "frame": ref.frame, "file": exc.path,
                                "reason": exc.problem})
                continue
            writer.add(PointBatch(scan.sequence, scan.frame, columns), row)
        record = writer.commit()
    except BaseException:
        writer.abort()
        raise
    if record is not None:
        payload = {**record.to_json(), "skipped": skipped}
        atomic_write_text(task_record_path(Path(out), name, task.name), json.dumps(payload, indent=1))
        return TaskResult(task.name, payload, skipped, seconds=time.perf_counter() - started)
    return TaskResult(task.name, None, skipped, seconds=time.perf_counter() - started)


class DatasetLock:
    """An exclusive lock on one dataset's partition of an output folder (O_EXCL lock file)."""

    def __init__(self, out: Path, dataset: str) -> None:
        self.path = out / "manifests" / dataset / ".lock"

    def __enter__(self) -> DatasetLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        holder = f"pid {os.getpid()} on {socket.gethostname()}"
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                if self._stale():
                    self.path.unlink(missing_ok=True)
                    continue
                raise BuildLockedError(self.path, self.path.read_text(errors="replace").strip()) from None
            with os.fdopen(fd, "w") as handle:
                handle.write(holder)
            return self
        raise BuildLockedError(self.path, "a lock that could not be taken over")

    def _stale(self) -> bool:
        """A lock left by a killed process on this host is taken over."""
        try:
            pid_text, _, host = self.path.read_text().partition(" on ")
            pid = int(pid_text.split()[1])
        except (OSError, ValueError, IndexError):
            return False
        if host.strip() != socket.gethostname():
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return pid == os.getpid()

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def _config(dataset: str, root: Path, options: ConvertOptions, label_map: LabelMap, chunk: int) -> dict:
    """What identifies a dataset's conversion; a re-run with another config needs --overwrite.

    The bad-scan policy is left out: good scans convert the same under either, and a task that skipped
    scans is redone under ``error`` (see ``record_matches``), so the bad scan is then reported.
    """
    settings = {k: v for k, v in asdict(options).items() if k != "on_bad_scan"}
    config = {"dataset": dataset, "src": str(root), "options": settings, "chunk_scans": chunk,
              "label_map_version": label_map.label_map_version, "schema_version": SCHEMA_VERSION,
              "schema_fingerprint": schema_fingerprint()}
    return json.loads(json.dumps(config))  # as it reads back from run.json (tuples become lists)


def remove_dataset(out: Path, dataset: str) -> None:
    for kind in ("points", "scans"):
        shutil.rmtree(dataset_dir(out, kind, dataset), ignore_errors=True)
    for path in (out / "manifests" / f"{dataset}.json",):
        path.unlink(missing_ok=True)
    tasks = out / "manifests" / dataset
    if tasks.exists():
        for child in tasks.iterdir():
            if child.name != ".lock":
                shutil.rmtree(child) if child.is_dir() else child.unlink()


def record_matches(record: dict, task: Task, on_bad_scan: str) -> bool:
    """A committed record is this task's when it holds exactly the task's scans (less the skipped);
    under ``error`` a task that skipped scans is not taken as done, so its bad scan is reported."""
    skipped = {(s["sequence"], s["frame"]) for s in record.get("skipped", [])}
    if skipped and on_bad_scan != "skip":
        return False
    expected = [[r.sequence, r.frame] for r in task.refs if (r.sequence, r.frame) not in skipped]
    return record.get("keys") == expected


def _committed(out: Path, dataset: str, task: Task, on_bad_scan: str) -> dict | None:
    """The task's record if it was committed with exactly these scans and its files are there."""
    path = task_record_path(out, dataset, task.name)
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    if not record_matches(record, task, on_bad_scan):
        return None
    if not ((out / record["points_file"]).is_file() and (out / record["scans_file"]).is_file()):
        return None
    return record


def resolve_source(dataset: str, src: str | Path | None) -> Path:
    """``--src``, else ``$COLA_RAW/DATASET``, else ``data/raw/DATASET``; the error says where it looked."""
    if src is not None:
        root = Path(src).expanduser()
        if not root.exists():
            raise BadInputError(root, f"--src does not exist (no {dataset} data there)")
        return root
    looked = []
    if os.environ.get("COLA_RAW"):
        looked.append(Path(os.environ["COLA_RAW"]) / dataset)
    looked.append(Path("data/raw") / dataset)
    for candidate in looked:
        if candidate.exists():
            return candidate
    places = " or ".join(str(p) for p in looked)
    raise ConfigError(f"no {dataset} data found at {places}; pass --src PATH, or set COLA_RAW to the "
                      f"folder that holds {dataset}/")


def convert(dataset: str, src: str | Path | None, out: str | Path, options: ConvertOptions | None = None,
            *, workers: int = 1, overwrite: bool = False, chunk_scans: int = DEFAULT_CHUNK_SCANS,
            scheduler: str | None = None,
            progress: Callable[[TaskResult, int, int], None] | None = None) -> RunReport:
    """Convert ``dataset`` found at ``src`` into shards under ``out``; see the module docstring."""
    options = options or ConvertOptions()
    if options.on_bad_scan not in ("error", "skip"):
        raise ConfigError(f"--on-bad-scan must be error or skip, not {options.on_bad_scan!r}")
    started = time.perf_counter()
    # DATASET@RECIPE writes the emulated variant of DATASET as its own dataset (see emulate.py).
    converter = get_converter(source_dataset(dataset))
    root = resolve_source(source_dataset(dataset), src)
    out = Path(out)
    label_map = default_label_map(converter, root, options)
    refs = converter.discover(root, options)
    tasks = plan_tasks(refs, chunk_scans)
    config = _config(dataset, root, options, label_map, chunk_scans)
    report = RunReport(dataset=dataset, out=str(out), tasks=len(tasks))
    with DatasetLock(out, dataset):
        run_file = out / "manifests" / dataset / "run.json"
        if overwrite:
            remove_dataset(out, dataset)
        elif run_file.is_file() and json.loads(run_file.read_text()) != config:
            raise ConfigError(f"{out} already holds dataset {dataset} converted with other settings "
                              f"(see {run_file}); pass --overwrite to replace it")
        first_run = not run_file.is_file()
        atomic_write_text(run_file, json.dumps(config, indent=1, sort_keys=True))
        results: dict[str, TaskResult] = {}
        todo = []
        for task in tasks:
            record = _committed(out, dataset, task, options.on_bad_scan)
            if record is not None:
                results[task.name] = TaskResult(task.name, record, record.get("skipped", []), resumed=True)
            else:
                todo.append(task)
        fresh: list[str] = []

        def on_done(result: TaskResult) -> None:
            results[result.task] = result
            fresh.append(result.task)
            if progress is not None:
                progress(result, len(results), len(tasks))

        try:
            run_tasks(dataset, str(root), str(out), todo, options, workers, scheduler, on_done)
        except BaseException:
            # Policy "error": leave the output as it was before this run (tasks of earlier runs stay).
            for name in fresh:
                _remove_task(out, dataset, name)
            if first_run and not any(r.resumed for r in results.values()):
                # Nothing of this dataset is left: forget the settings too, so that a re-run with
                # others (``--on-bad-scan skip`` after a bad scan) is not refused as a settings change.
                run_file.unlink(missing_ok=True)
            raise
        _remove_stale_parts(out, dataset, {t.name for t in tasks})
        manifest = write_manifest(out, dataset, config, [results[t.name] for t in tasks], label_map)
    report.scans = manifest["totals"]["scans"]
    report.points = manifest["totals"]["points"]
    report.coarse_hist = manifest["totals"]["coarse"]
    report.tasks_resumed = sum(1 for r in results.values() if r.resumed)
    report.skipped = [s for t in tasks for s in results[t.name].skipped]
    report.seconds = time.perf_counter() - started
    return report


def _remove_task(out: Path, dataset: str, task: str) -> None:
    record_path = task_record_path(out, dataset, task)
    for kind in ("points", "scans"):
        (dataset_dir(out, kind, dataset) / f"part-{task}.parquet").unlink(missing_ok=True)
    record_path.unlink(missing_ok=True)


def _remove_stale_parts(out: Path, dataset: str, planned: set[str]) -> None:
    """Part files and records of tasks not in this plan (e.g. left by a run with other settings)."""
    for kind in ("points", "scans"):
        folder = dataset_dir(out, kind, dataset)
        if folder.is_dir():
            for part in folder.glob("part-*.parquet"):
                if part.name.removeprefix("part-").removesuffix(".parquet") not in planned:
                    part.unlink()
            for tmp in folder.glob(".part-*.tmp-*"):
                tmp.unlink()
    records = out / "manifests" / dataset / "tasks"
    if records.is_dir():
        for record in records.glob("*.json"):
            if record.stem not in planned:
                record.unlink()


def write_manifest(out: Path, dataset: str, config: dict, results: list[TaskResult],
                   label_map: LabelMap) -> dict:
    """The dataset's manifest: the config, every committed task's record, totals and the label table."""
    records = [r.record for r in results if r.record is not None]
    coarse = np.zeros(256, dtype=np.int64)
    for record in records:
        for key, count in record["coarse_hist"].items():
            coarse[int(key)] += count
    offset, lut, known = label_map.table("cola7")
    label_table = {str(int(i) + offset): int(lut[i]) for i in np.flatnonzero(known)}
    manifest = {
        "dataset": dataset, "schema_version": SCHEMA_VERSION, "schema_fingerprint": schema_fingerprint(),
        "label_map_version": label_map.label_map_version, "config": config,
        "label_table_cola7": label_table,
        "label_map": label_map.to_json(),  # the exact map, for label sets read from the build alone
        "tasks": records,
        "skipped": [s for r in results for s in r.skipped],
        "totals": {"scans": sum(r["n_scans"] for r in records), "points": sum(r["n_points"] for r in records),
                   "coarse": {str(k): int(coarse[k]) for k in list(range(7)) + [255]}},
    }
    atomic_write_text(out / "manifests" / f"{dataset}.json", json.dumps(manifest, indent=1))
    return manifest
