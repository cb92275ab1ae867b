"""The ``cola-etl`` command line: thin wrappers over the pipeline functions (no domain logic here)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import click
import typer
from rich.console import Console
from rich.table import Table

from cola_etl.schema.errors import ColaError

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Turn LiDAR segmentation datasets into one COLA training set of Parquet shards.")
# Tables are read in logs and CI too: wide enough there not to elide columns.
out_console = Console(width=None if sys.stdout.isatty() else 200)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else 200)


@app.command()
def datasets() -> None:
    """The dataset names a converter exists for."""
    from cola_etl.converters import available

    for name in available():
        print(name)


def _progress_printer(dataset: str):
    if err_console.is_terminal:
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn(f"[bold]{dataset}"), BarColumn(), TextColumn("{task.completed}/{task.total} tasks"),
                       TextColumn("{task.fields[rate]}"), TimeRemainingColumn(), console=err_console,
                       transient=True)
        state: dict = {}

        def update(result, done: int, total: int) -> None:
            if "id" not in state:
                bar.start()
                state["id"] = bar.add_task(dataset, total=total, rate="")
            points = (result.record or {}).get("n_points", 0)
            rate = f"{points / result.seconds / 1e6:.2f} Mpts/s" if result.seconds else ""
            bar.update(state["id"], completed=done, rate=rate)
            if done == total:
                bar.stop()

        return update

    def log(result, done: int, total: int) -> None:
        record = result.record or {}
        err_console.print(f"{dataset}: task {result.task} done ({done}/{total}): "
                          f"{record.get('n_scans', 0)} scans, {record.get('n_points', 0)} points, "
                          f"{result.seconds:.1f} s, {len(result.skipped)} skipped", highlight=False)

    return log


def print_report(report) -> None:
    table = Table(title=f"converted {report.dataset} into {report.out}")
    for column in ("scans", "points", "tasks", "resumed", "skipped", "seconds", "Mpts/s"):
        table.add_column(column, justify="right")
    table.add_row(str(report.scans), str(report.points), str(report.tasks), str(report.tasks_resumed),
                  str(len(report.skipped)), f"{report.seconds:.1f}", f"{report.points_per_second / 1e6:.2f}")
    out_console.print(table)
    for skipped in report.skipped:
        err_console.print(f"skipped {skipped['sequence']}/{skipped['frame']}: {skipped['file']}: "
                          f"{skipped['reason']}", highlight=False)


@app.command()
def convert(
    dataset: Annotated[str, typer.Argument(help="semantickitti, nuscenes, waymo, ... (see `cola-etl datasets`)")],
    out: Annotated[Path, typer.Option("--out", help="the build folder (may hold other datasets)")],
    src: Annotated[Path | None, typer.Option(help="the raw dataset root; default $COLA_RAW/DATASET "
                                                  "else data/raw/DATASET")] = None,
    on_bad_scan: Annotated[str, typer.Option(help="error: stop and change nothing; skip: convert "
                                                  "every good scan and report the bad ones")] = "error",
    label_policy: Annotated[str, typer.Option(help="default, or paper (extension classes -> ignore)")] = "default",
    workers: Annotated[int, typer.Option(help="dask worker processes")] = 1,
    scheduler: Annotated[str | None, typer.Option(help="a dask.distributed scheduler, tcp://host:8786")] = None,
    overwrite: Annotated[bool, typer.Option(help="replace this dataset's shards in OUT")] = False,
    unlabelled: Annotated[bool, typer.Option("--unlabelled", help="also convert scans without labels "
                                                                  "(sweeps, test sets): coarse 255")] = False,
    split: Annotated[list[str] | None, typer.Option(help="only these splits (repeatable)")] = None,
    version: Annotated[str | None, typer.Option(help="nuScenes: v1.0-trainval, v1.0-mini, v1.0-test")] = None,
    format: Annotated[str | None, typer.Option(help="Waymo: parquet (v2) or tfrecord (v1); "
                                                    "detected by default")] = None,
    top_only: Annotated[bool, typer.Option(help="Waymo: only the TOP laser")] = False,
    topic: Annotated[str | None, typer.Option(help="MCAP: the PointCloud2 topic")] = None,
    labels: Annotated[Path | None, typer.Option(help="MCAP / LAS: a label map file (TOML)")] = None,
    label_field: Annotated[str | None, typer.Option(help="MCAP / LAS: the per-point label field")] = None,
    intensity_scale: Annotated[float | None, typer.Option(help="MCAP: divide intensity by this")] = None,
    radius: Annotated[float | None, typer.Option(help="KITTI-360: label transfer radius, m (0.5)")] = None,
    chunk_scans: Annotated[int, typer.Option(help="scans per task (part file)")] = 200,
    report: Annotated[Path | None, typer.Option(help="write the run report as JSON here")] = None,
    emulate: Annotated[str | None, typer.Option(help="also write emulated sensor variants, each as its own "
                                                     "dataset NAME@RECIPE: comma-separated beams32, "
                                                     "beams16, beams16-az2 or sensor profiles (hdl32, "
                                                     "vlp16, ...)")] = None,
) -> None:
    """Convert one dataset into OUT (its own partition); resumes committed tasks of an earlier run."""
    from cola_etl.converters.base import ConvertOptions
    from cola_etl.pipeline.convert import convert as run_convert

    options = ConvertOptions(
        on_bad_scan=on_bad_scan, label_policy=label_policy, include_unlabelled=unlabelled,
        splits=tuple(split or ()), version=version, format=format, top_only=top_only, topic=topic,
        labels=str(labels) if labels else None, label_field=label_field, intensity_scale=intensity_scale,
        extra={"radius": str(radius)} if radius is not None else {})
    from cola_etl.pipeline.emulate import parse_recipes, variant_dataset

    variants = [variant_dataset(dataset, r.name) for r in parse_recipes(emulate or "")]
    results = []
    for name in [dataset, *variants]:  # the parent first, then each emulated variant
        results.append(run_convert(name, src, out, options, workers=workers, overwrite=overwrite,
                                   chunk_scans=chunk_scans, scheduler=scheduler,
                                   progress=_progress_printer(name)))
        print_report(results[-1])
    if report is not None:
        body = results[0].to_json()
        if variants:
            body["variants"] = [r.to_json() for r in results[1:]]
        report.write_text(json.dumps(body, indent=1))


@app.command()
def build(
    config: Annotated[Path | None, typer.Argument(help="a build config (TOML), e.g. "
                                                       "configs/example-real.toml")] = None,
    out: Annotated[str, typer.Option("--out", help="the build folder, or s3://bucket/prefix")] = "data/cola",
    demo: Annotated[bool, typer.Option("--demo", help="write the embedded demo world and build it")] = False,
    demo_dir: Annotated[Path, typer.Option(help="where --demo writes the raw trees")] = Path("data/demo"),
    demo_scans: Annotated[int | None, typer.Option(help="--demo: scans per sequence")] = None,
    demo_sequences: Annotated[int | None, typer.Option(help="--demo: sequences per source")] = None,
    demo_points_scale: Annotated[float | None, typer.Option(help="--demo: azimuth density factor")] = None,
    demo_only: Annotated[str | None, typer.Option(help="--demo: only these datasets (a,b,...)")] = None,
    workers: Annotated[int | None, typer.Option(help="dask worker processes (default: the config's)")] = None,
    scheduler: Annotated[str | None, typer.Option(help="dask.distributed scheduler tcp://HOST:8786")] = None,
    overwrite: Annotated[bool, typer.Option(help="replace the datasets of this build in OUT")] = False,
    report: Annotated[Path | None, typer.Option(help="also write the run report as JSON here")] = None,
) -> None:
    """Convert every source of CONFIG (or the demo world) into one build, validate it and summarise it."""
    from cola_etl.pipeline import build as builder
    from cola_etl.schema.errors import ConfigError

    if demo == (config is not None):
        raise ConfigError("cola-etl build: give either a CONFIG file or --demo (not both, not neither)")
    if demo:
        only = [name.strip() for name in demo_only.split(",")] if demo_only else None
        sources, note = builder.demo_sources(demo_dir, scans=demo_scans, sequences=demo_sequences,
                                             points_scale=demo_points_scale, only=only)
        err_console.print(note, highlight=False)
        plan = builder.BuildConfig(sources=sources, origin="demo", workers=2)
    else:
        plan = builder.load_config(config)
    progress = builder.RichProgress(err_console) if err_console.is_terminal else builder.LogProgress()
    result = builder.build(plan, out, workers=workers, scheduler=scheduler, overwrite=overwrite,
                           progress=progress)
    table = Table(title=f"built {len(result.datasets)} datasets into {out} in {result.seconds:.1f} s")
    for column in ("dataset", "scans", "points", "tasks", "resumed", "skipped", "done at s"):
        table.add_column(column, justify="right")
    for name, part in result.datasets.items():
        table.add_row(name, str(part.scans), str(part.points), str(part.tasks), str(part.tasks_resumed),
                      str(len(part.skipped)), f"{part.seconds:.1f}")
    out_console.print(table)
    for name, part in result.datasets.items():
        for skipped in part.skipped:
            err_console.print(f"{name}: skipped {skipped['sequence']}/{skipped['frame']}: {skipped['file']}: "
                              f"{skipped['reason']}", highlight=False)
    if report is not None:
        report.write_text(json.dumps(result.to_json(), indent=1))
    _validate_or_exit(out)
    from cola_etl.pipeline.storage import is_remote

    if is_remote(out):
        stats(out)
    else:
        inspect(Path(out), as_json=False)


@app.command()
def inspect(
    root: Annotated[Path, typer.Argument(help="a build folder")],
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """A summary per dataset: scans, points, COLA-7 class shares."""
    from cola_etl.pipeline.inspect import COARSE_KEYS, summarise
    from cola_etl.schema.labels import label_sets

    summary = summarise(root)
    if as_json:
        print(json.dumps(summary, indent=1))
        return
    names = list(label_sets()["cola7"].classes) + ["ignore"]
    table = Table(title=f"COLA build {root}")
    for column in ["dataset", "scans", "points"] + names:
        table.add_column(column, justify="right")
    for name, entry in summary["datasets"].items():
        total = max(entry["points"], 1)
        shares = [f"{100 * entry['coarse'][k] / total:.1f}%" for k in COARSE_KEYS]
        table.add_row(name, str(entry["scans"]), str(entry["points"]), *shares)
    out_console.print(table)


@app.command()
def validate(root: Annotated[str, typer.Argument(help="a build folder, or s3://bucket/prefix")]) -> None:
    """Exit 0 if and only if every shard matches its manifest and the schema."""
    _validate_or_exit(root)


def _validate_or_exit(root: str) -> None:
    """Print every problem of the build at ``root`` and exit 1 if there is any."""
    from cola_etl.pipeline.validate import validate as run_validate

    problems = run_validate(root)
    for problem in problems:
        err_console.print(problem, highlight=False, soft_wrap=True)
    if problems:
        err_console.print(f"{len(problems)} problem(s) found in {root}")
        raise typer.Exit(1)
    out_console.print(f"{root}: valid")


@app.command()
def stats(
    root: Annotated[str, typer.Argument(help="a build folder or URL (s3://bucket/cola)")],
    plot: Annotated[Path | None, typer.Option(help="also write the class-distribution PNG here")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """Per dataset and split: scans, points, points per scan, COLA-7 classes, ignore share, rings."""
    from cola_etl.pipeline import stats as build_stats

    summary = build_stats.compute(root)
    if plot is not None:
        err_console.print(f"plot written to {build_stats.plot(summary, plot)}", highlight=False)
    if as_json:
        print(json.dumps(summary, indent=1))
        return
    names = build_stats.coarse_names()
    table = Table(title=f"COLA build {root}: per dataset and split")
    for column in ["dataset", "split", "scans", "points", "pts/scan", "rings"] + names + ["ignore"]:
        table.add_column(column, justify="right")
    for name, entry in summary["datasets"].items():
        for split, part in [("all", entry["all"])] + list(entry["splits"].items()):
            if split != "all" and len(entry["splits"]) == 1:
                continue
            shares = [f"{100 * part['coarse_share'][n]:.1f}%" for n in names]
            table.add_row(name, split, str(part["scans"]), str(part["points"]),
                          f"{part['points_per_scan']['mean']:.0f}", f"{part['rings']['mean_per_scan']:.0f}",
                          *shares, f"{100 * part['ignore_share']:.1f}%")
    out_console.print(table)


@app.command()
def labels(
    dataset: Annotated[str, typer.Argument(help="a dataset name, e.g. semantickitti")],
    set_name: Annotated[str, typer.Option(
        "--set", help="cola9, cola7, cola5, fine, union, intersection or multihead")] = "cola7",
    policy: Annotated[str, typer.Option("--label-policy", help="default or paper")] = "default",
    as_json: Annotated[bool, typer.Option("--json", help="machine-readable output")] = False,
) -> None:
    """The mapping table of a dataset: fine id -> name -> coarse class."""
    from cola_etl.schema.labels import describe, load_label_map

    rows = describe(load_label_map(dataset, policy), set_name)
    if as_json:
        print(json.dumps({"dataset": dataset, "set": set_name, "policy": policy, "classes": rows}, indent=1))
        return
    table = Table(title=f"{dataset} -> {set_name} ({policy} policy)")
    for column in ("id", "name", "cola9", set_name, "origin", "shared"):
        table.add_column(column)
    for row in rows:
        table.add_row(str(row["id"]), row["name"], row["cola9"], f"{row['target_id']} {row['target']}",
                      row["origin"], row["shared"])
    out_console.print(table)


@app.command()
def bench(
    case: Annotated[list[str] | None, typer.Option(help="run only these cases (repeatable): label_remap, "
                                                        "conversion, storage, scaling, memory, loader")] = None,
    scans: Annotated[int, typer.Option(help="120k-point scans per conversion run")] = 20,
    results: Annotated[Path, typer.Option(help="JSON results")] = Path("bench/results.json"),
    table: Annotated[Path, typer.Option(help="the Markdown table")] = Path("docs/benchmarks.md"),
) -> None:
    """Measure cola-etl against its baselines in one process run and report ratios (never fails on speed)."""
    from cola_etl.pipeline import bench as benchmarks

    chosen = tuple(case) if case else benchmarks.CASES
    benchmarks.run(chosen, scans=scans, out_json=results, out_md=table, log=out_console.print)
    out_console.print(f"results: {results}, table: {table}")


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="where the native-layout trees go")] = Path("data/demo"),
    sequences: Annotated[int, typer.Option(help="sequences (scenes, segments) per source")] = 2,
    scans: Annotated[int, typer.Option(help="scans per sequence")] = 2,
    points_scale: Annotated[float, typer.Option(help="share of each sensor's azimuth columns (0-4]")] = 1.0,
    seed: Annotated[int, typer.Option(help="the world seed")] = 0,
    range_view: Annotated[Path | None, typer.Option(
        help="instead: write a range-view PNG of one scan per sensor into this folder")] = None,
) -> None:
    """Write the embedded demo world: every source in its native layout."""
    if range_view is not None:
        from cola_etl.pipeline.demo.rangeview import render

        for path in render(range_view, seed=seed):
            out_console.print(str(path), highlight=False)
        return
    from cola_etl.pipeline.demo import write_demo

    result = write_demo(out, sequences=sequences, scans=scans, points_scale=points_scale, seed=seed)
    table = Table(title=f"demo world -> {out}")
    for column in ("source", "scans", "points", "seconds", "root / note"):
        table.add_column(column)
    for s in result.sources:
        where = f"{s.root} {s.note}".strip() if s.available else s.note
        table.add_row(s.dataset, str(len(s.recorded)), str(s.n_points), f"{s.seconds:.1f}", where)
    out_console.print(table)


@app.command()
def train(
    root: Annotated[str, typer.Argument(help="a build folder or fsspec URL (s3://bucket/cola)")],
    datasets: Annotated[str | None, typer.Option(help="only these datasets (a,b,...); default all")] = None,
    splits: Annotated[str, typer.Option(help="splits (none: datasets without one)")] = "train,none",
    label_set: Annotated[str, typer.Option(help="fine, cola9, cola7, cola5, union, intersection, "
                                                "multihead")] = "cola7",
    epochs: Annotated[int, typer.Option(help="epochs to reach (a resumed run continues to this)")] = 1,
    batch_size: Annotated[int, typer.Option(help="scans per batch")] = 4,
    workers: Annotated[int, typer.Option(help="DataLoader worker processes")] = 2,
    lr: Annotated[float, typer.Option(help="AdamW learning rate")] = 1e-3,
    max_steps: Annotated[int | None, typer.Option(help="stop after this many steps in all")] = None,
    checkpoint: Annotated[Path | None, typer.Option(help="resume from / save to this file")] = None,
    seed: Annotated[int, typer.Option(help="the order and augmentation seed")] = 0,
    weights: Annotated[str | None, typer.Option(help="mixing shares: nuscenes=2,semantickitti=1")] = None,
    one_source_per_batch: Annotated[bool, typer.Option(help="draw each batch from one source")] = False,
    drop_intensity: Annotated[bool, typer.Option(help="zero the intensity (domain generalisation)")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="print the report as JSON")] = False,
) -> None:
    """Train the small reference model (training/model.py) on a build, resumable from --checkpoint."""
    from cola_etl.training import trainer

    def names(text: str | None) -> list[str] | None:
        return [n.strip() for n in text.split(",") if n.strip()] if text else None

    report = trainer.run(root, datasets=names(datasets), splits=names(splits), label_set=label_set,
                         epochs=epochs, batch_size=batch_size, workers=workers, lr=lr, max_steps=max_steps,
                         checkpoint=checkpoint, seed=seed, weights=trainer.parse_weights(weights),
                         one_source_per_batch=one_source_per_batch, drop_intensity=drop_intensity)
    summary = {"steps": report.steps, "epochs_done": report.epochs_done,
               "resumed_from_step": report.resumed_from_step,
               "first_loss": report.losses[0] if report.losses else None,
               "last_loss": report.losses[-1] if report.losses else None, "train_miou": report.miou}
    if as_json:
        print(json.dumps(summary))
    else:
        out_console.print(", ".join(f"{k} {v}" for k, v in summary.items()), highlight=False)


export_app = typer.Typer(no_args_is_help=True, help="Export a build's shards to LAS/LAZ or MCAP.")
app.add_typer(export_app, name="export")


@export_app.command("las")
def export_las(
    shards: Annotated[Path, typer.Argument(help="a build folder")],
    out: Annotated[Path, typer.Option("--out", help="folder for the files (one sub-folder per dataset)")],
    dataset: Annotated[list[str] | None,
                       typer.Option("--dataset", help="only these datasets (repeatable)")] = None,
    per: Annotated[str, typer.Option(help="one file per 'scan' or per 'sequence'")] = "scan",
    laz: Annotated[bool, typer.Option("--laz", help="write compressed .laz (lazrs)")] = False,
) -> None:
    """LAS 1.4 files (format 7: coarse colour, ASPRS class; fine label, coarse, ring as extra dimensions)."""
    from cola_etl.pipeline.export import export_las as run

    files = run(shards, out, dataset or None, per=per, compress=laz)
    out_console.print(f"{len(files)} file(s) written under {out}", highlight=False)


@export_app.command("mcap")
def export_mcap(
    shards: Annotated[Path, typer.Argument(help="a build folder")],
    out: Annotated[Path, typer.Option("--out", help="the .mcap file to write")],
    dataset: Annotated[list[str] | None,
                       typer.Option("--dataset", help="only these datasets (repeatable)")] = None,
    profile: Annotated[str, typer.Option(help="ros2 (CDR) or ros1")] = "ros2",
) -> None:
    """One MCAP recording: a sensor_msgs/PointCloud2 topic per dataset (/cola/NAME), poses on /tf."""
    from cola_etl.pipeline.export import export_mcap as run

    out_console.print(f"written {run(shards, out, dataset or None, profile=profile)}", highlight=False)


def main() -> None:
    """Console entry point: typed errors become a one-line message and exit code 1."""
    try:
        code = app(standalone_mode=False)  # click returns the code of typer.Exit here instead of raising
    except ColaError as exc:
        err_console.print(f"error: {exc}", highlight=False, soft_wrap=True)
        sys.exit(1)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except click.exceptions.Abort:
        sys.exit(130)
    if isinstance(code, int):
        sys.exit(code)


if __name__ == "__main__":
    main()
