"""The COLA experiments in miniature (issue 14): COLA-DG, the SK16 / SK32 study, COLA-S2S, COLA-PT and the
label-set study, as one command that builds (or is given) a build, trains every run with ``cola-etl
train``'s code, scores it and renders ``docs/experiments.md`` from the runs' JSON.

    python -m cola_etl.training.experiments run configs/experiments/quick.toml      # make experiments-quick
    python -m cola_etl.training.experiments run configs/experiments/full.toml       # make experiments
    python -m cola_etl.training.experiments render                                    # docs only, from JSON

``configs/experiments/cola.toml`` says what each setting trains on and where it is scored; a profile
(quick / full / gpu) says how big: the demo build, steps, model presets, seeds, fractions. Every run is
one training config (written to ``RUN_DIR/config.toml``, runnable alone with ``cola-etl train``) trained
in its own process (``jobs`` side by side, ``threads`` torch threads each), then scored on its targets
with the trainer's confusion matrix (``training.metrics``: one matrix over all scans of a target, ignore
dropped, mIoU over the classes present). Panda64 / PandaFF are PandaSet's scans restricted to
``laser == 0`` / ``1``, which ``cola-etl eval`` cannot select, so scoring is done here, per point, with
the same model and matrix (``tests/test_experiments.py`` checks it agrees with ``cola-etl eval``).

Results: ``RUNS/<profile>/<run>/`` holds the trainer's RUN_DIR; the small JSON of each run (its
``report.json`` without checkpoints, and ``scores.json``) is copied to ``docs/experiments/<profile>/``,
and ``render`` writes the tables and PNGs from those files alone. Nothing in the tables is typed in.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cola_etl.schema.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
DESIGN = ROOT / "configs" / "experiments" / "cola.toml"
DOCS = ROOT / "docs"
RESULTS_FORMAT = "cola-etl/experiment-run/1"
ALL_SPLITS = ["train", "val", "test", "none"]


# ---------------------------------------------------------------------------------------------- plan


@dataclass
class Target:
    name: str
    dataset: str
    splits: list[str]
    laser: int | None = None

    def to_dict(self) -> dict:
        return {"name": self.name, "dataset": self.dataset, "splits": self.splits, "laser": self.laser}


@dataclass
class Run:
    """One training run: its config (the trainer's TOML as a dict), where it is scored, what it needs."""

    id: str
    family: str
    setting: str
    config: dict
    targets: list[Target]
    after: str | None = None  # the run whose checkpoint it fine-tunes from
    facts: dict = field(default_factory=dict)  # seed, model, fraction: what the tables group by


def _read_toml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"{path}: no such experiment file")
    try:
        return tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from exc


def _targets(table: Mapping, where: str) -> list[Target]:
    out = []
    for name, entry in table.items():
        unknown = set(entry) - {"dataset", "splits", "laser"}
        if unknown or "dataset" not in entry:
            raise ConfigError(f"{where}: target {name} needs dataset (and optional splits, laser), "
                              f"not {sorted(unknown)}")
        out.append(Target(name, entry["dataset"], list(entry.get("splits", ALL_SPLITS)), entry.get("laser")))
    return out


def _slug(text: str) -> str:
    keep = "".join(c.lower() if c.isalnum() else "-" for c in text)
    return "-".join(part for part in keep.split("-") if part)


def train_config(profile: Mapping, build: str, sources: Sequence[str], *, label_set: str, seed: int,
                 preset: str, drop_intensity: bool, steps: int, finetune: str = "",
                 val_scans: int = 4) -> dict:
    """One run's training config (configs/train/*.toml keys)."""
    t = profile["train"]
    return {
        "build": build, "label_set": label_set, "seed": seed,
        "train": {"datasets": list(sources), "splits": ["train", "none"], "drop_intensity": drop_intensity,
                  "batch_size": int(t["batch_size"]), "workers": 0, "threads": int(t.get("threads", 0)),
                  "steps": int(steps), "log_every": max(1, steps // 20), "checkpoint_every": max(1, steps)},
        "model": {"preset": preset},
        "optim": {"name": "adamw", "lr": float(t["lr"]), "schedule": "cosine",
                  "warmup_steps": min(10, steps // 10)},
        # The trainer's own validation at the end only, on the training sources' val scans: a few where the
        # run is scored on its targets here, all where it is the score (``val_scans`` 0).
        "val": {"datasets": [], "splits": ["val"], "every": 0, "max_scans": int(val_scans)},
        "finetune": {"checkpoint": finetune, "new_head": True},
    }


def plan(profile: Mapping, design: Mapping, build: str, fraction_builds: Mapping[float, str]) -> list[Run]:
    """Every run of the profile, in an order where a fine-tune comes after its pre-training."""
    where = str(DESIGN)
    targets = _targets(design["targets"], where)
    held_in = _targets(design.get("held_in", {}), where)
    t, models, do = profile["train"], profile["models"], profile["do"]
    steps, ft_steps = int(t["steps"]), int(t["finetune_steps"])
    runs: list[Run] = []

    def add(run: Run) -> Run:
        runs.append(run)
        return run

    dg = design["dg"]
    for seed in do["dg_seeds"]:
        for setting, sources in dg["settings"].items():
            add(Run(f"dg-{_slug(setting)}-s{seed}", "dg", setting,
                    train_config(profile, build, sources, label_set=dg["label_set"], seed=seed,
                                 preset=models["srunet"], drop_intensity=dg["drop_intensity"], steps=steps),
                    targets + held_in, facts={"seed": seed, "model": "srunet"}))
    first_seed = do["dg_seeds"][0]

    def dg_run(setting_index: int) -> str:
        setting = list(dg["settings"])[setting_index]
        return f"dg-{_slug(setting)}-s{first_seed}"

    if do.get("beams"):
        beams = design["beams"]
        for model in ("srunet", "rangeview"):
            for setting, sources in beams["settings"].items():
                run_id = f"beams-{model}-{_slug(setting)}"
                if model == "srunet" and list(sources) == list(dg["settings"][list(dg["settings"])[0]]):
                    # SK alone with the SRU-Net is the DG single-source run: scored again under this name.
                    runs.append(Run(run_id, "beams", setting, {}, targets + held_in, after=dg_run(0),
                                    facts={"model": model, "alias_of": dg_run(0)}))
                    continue
                add(Run(run_id, "beams", setting,
                        train_config(profile, build, sources, label_set=beams["label_set"], seed=first_seed,
                                     preset=models[model], drop_intensity=beams["drop_intensity"], steps=steps),
                        targets + held_in, facts={"model": model}))

    for family in ("s2s", "pt"):
        if family == "s2s" and not do.get("s2s_fractions"):
            continue
        if family == "pt" and not do.get("pt"):
            continue
        spec = design[family]
        score = _targets({spec["target"]: spec["score"]}, where)
        pre_id = f"{family}-pretrain"
        add(Run(pre_id, family, "pre-training", train_config(
            profile, build, spec["pretrain"], label_set=spec["pretrain_label_set"], seed=first_seed,
            preset=models["srunet"], drop_intensity=False, steps=steps), [], facts={"role": "pretrain"}))
        starts = {"COLA pre-trained": pre_id, "from scratch": ""}
        if family == "pt":
            single = f"{family}-pretrain-single"
            add(Run(single, family, "pre-training", train_config(
                profile, build, spec["single"], label_set=spec["pretrain_label_set"], seed=first_seed,
                preset=models["srunet"], drop_intensity=False, steps=steps), [], facts={"role": "pretrain"}))
            starts = {"COLA pre-trained (without the target)": pre_id,
                      f"pre-trained on {' + '.join(spec['single'])}": single, "from scratch": ""}
        fractions = do["s2s_fractions"] if family == "s2s" else [1.0]
        for fraction in fractions:
            data = fraction_builds.get(float(fraction), build) if family == "s2s" else build
            for setting, start in starts.items():
                checkpoint = f"@{start}" if start else ""  # resolved to the run's checkpoint at run time
                add(Run(f"{family}-{_slug(setting)}-{_pct(fraction)}", family, setting, train_config(
                    profile, data, [spec["target"]], label_set=spec["label_set"], seed=first_seed,
                    preset=models["srunet"], drop_intensity=False, steps=ft_steps if start else steps,
                    finetune=checkpoint), score, after=start or None,
                    facts={"fraction": float(fraction), "score_build": build}))

    labels = design["labels"]
    for label_set in do.get("label_sets", []):
        shared = label_set in ("cola5", "cola7", "cola9")
        add(Run(f"labels-{label_set}", "labels", label_set, train_config(
            profile, build, labels["sources"], label_set=label_set, seed=first_seed, preset=models["srunet"],
            drop_intensity=labels["drop_intensity"], steps=steps, val_scans=4 if shared else 0),
            targets + held_in if shared else [],
            facts={"label_set": label_set, "scored_by": "targets" if shared else "validation"}))
    return runs


def _pct(fraction: float) -> str:
    return f"{fraction * 100:g}pct".replace(".", "p")


# ----------------------------------------------------------------------------- builds of the demo world


def _cli() -> list[str]:
    return [sys.executable, "-m", "cola_etl.pipeline.cli"]


def demo_build(profile: Mapping, out: Path, log: Callable[[str], None]) -> str:
    """The profile's demo build (``cola-etl build --demo``; reused while its parameters are the same)."""
    b = profile["build"]
    design = _read_toml(DESIGN)
    names = sorted({*design["dg"]["settings"]["SemanticKITTI only"], *_all_sources(design),
                    *(t["dataset"] for t in design["targets"].values())})
    build = out / "build"
    cmd = [*_cli(), "build", "--demo", "--out", str(build), "--demo-dir", str(out / "raw"),
           "--demo-sequences", str(b["sequences"]), "--demo-scans", str(b["scans"]),
           "--demo-points-scale", str(b["points_scale"]), "--demo-only", ",".join(names), "--workers", "2"]
    if not (build / "manifests" / "_build.json").is_file():
        log("$ " + " ".join(cmd[2:]))
        _check(subprocess.run(cmd, capture_output=True, text=True), cmd)
    return str(build)


def _all_sources(design: Mapping) -> set[str]:
    out: set[str] = set()
    for family in ("dg", "beams"):
        for sources in design[family]["settings"].values():
            out |= {s.split("@")[0] for s in sources}
    for family in ("s2s", "pt"):
        out |= set(design[family]["pretrain"]) | {design[family]["target"]}
    return out | set(design["labels"]["sources"])


def _check(result: subprocess.CompletedProcess, cmd: Sequence[str]) -> None:
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd))} failed ({result.returncode}):\n"
                           f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}")


def fraction_tree(src: Path, out: Path, fraction: float, seed: int, skip: Sequence[str] = ("08",)) -> int:
    """A SemanticKITTI tree holding a seeded ``fraction`` of ``src``'s training scans (at least one), as
    links to the same files; the validation sequences (``skip``) are left out. Returns the scans kept."""
    scans = sorted((seq.name, path.stem) for seq in (src / "sequences").iterdir() if seq.name not in skip
                   for path in (seq / "velodyne").glob("*.bin"))
    if not scans:
        raise ConfigError(f"{src}: no SemanticKITTI training scans to take a share of")
    k = max(1, int(round(fraction * len(scans))))
    chosen = sorted(scans[i] for i in np.random.default_rng(seed).choice(len(scans), k, replace=False))
    if out.exists():
        shutil.rmtree(out)
    for sequence in sorted({s for s, _ in chosen}):
        seq_src, seq_out = src / "sequences" / sequence, out / "sequences" / sequence
        (seq_out / "velodyne").mkdir(parents=True)
        (seq_out / "labels").mkdir()
        for name in ("calib.txt", "poses.txt", "times.txt"):
            if (seq_src / name).is_file():
                os.symlink((seq_src / name).resolve(), seq_out / name)
        for seq, stem in chosen:
            if seq == sequence:
                os.symlink((seq_src / "velodyne" / f"{stem}.bin").resolve(), seq_out / "velodyne" / f"{stem}.bin")
                os.symlink((seq_src / "labels" / f"{stem}.label").resolve(), seq_out / "labels" / f"{stem}.label")
    return k


def fraction_builds(profile: Mapping, out: Path, raw: Path | None, log: Callable[[str], None]) -> dict[float, str]:
    """fraction -> a build holding only that share of the S2S target's training scans (1.0: the main build)."""
    fractions = [float(f) for f in profile["do"].get("s2s_fractions", []) if float(f) < 1.0]
    target = _read_toml(DESIGN)["s2s"]["target"]
    if not fractions:
        return {}
    if raw is None or target != "semantickitti":
        raise ConfigError("S2S shares are cut from the demo's raw SemanticKITTI tree; with --data, give "
                          "the share builds yourself or set [do] s2s_fractions = [1.0]")
    builds = {}
    for fraction in fractions:
        tree = out / "raw-shares" / f"{target}-{_pct(fraction)}"
        kept = fraction_tree(raw / target, tree, fraction, seed=0)
        build = out / f"build-{target}-{_pct(fraction)}"
        config = out / f"build-{target}-{_pct(fraction)}.toml"
        config.write_text(f'[build]\nworkers = 1\n\n[[source]]\ndataset = "{target}"\nroot = "{tree}"\n')
        if not (build / "manifests" / "_build.json").is_file():
            cmd = [*_cli(), "build", str(config), "--out", str(build)]
            log(f"$ {' '.join(cmd[2:])}   ({kept} training scans)")
            _check(subprocess.run(cmd, capture_output=True, text=True), cmd)
        builds[fraction] = str(build)
    return builds


# ---------------------------------------------------------------------------------------- scoring


def score(run_dir: str | os.PathLike, build: str, targets: Sequence[Target], batch_size: int = 2) -> dict[str, dict]:
    """The run's checkpoint scored on each target: one confusion matrix over all its scans (points of
    ``laser`` only, where given), as ``cola-etl eval`` counts it; name -> ``{"miou", "iou", "points",
    "scans"}``. Targets reading the same scans (Panda64 / PandaFF) share one pass of the model."""
    import torch

    from .dataset import ColaDataset
    from .evaluate import device_for, eval_transforms, load_checkpoint, model_from_checkpoint, to_device
    from .metrics import ConfusionMatrix
    from .models import ModelSpec

    device = device_for()
    state = load_checkpoint(run_dir, device)
    spec = ModelSpec.from_dict(state["spec"])
    columns = ["laser"] + (["ring"] if spec.name == "rangeview" else [])
    model = model_from_checkpoint(state, device)
    groups: dict[tuple, list[Target]] = {}
    for target in targets:
        groups.setdefault((target.dataset, tuple(target.splits)), []).append(target)
    out: dict[str, dict] = {}
    for (name, splits), members in groups.items():
        dataset = ColaDataset(build, datasets=[name], splits=list(splits), label_set=state["label_set"],
                              transforms=eval_transforms(state["drop_intensity"]), batch_size=batch_size,
                              shuffle=False, rank=0, world_size=1, columns=columns)
        if list(dataset.class_names) != list(state["class_names"]):
            raise ConfigError(f"{members[0].name}: the {state['label_set']} classes of {name} are not the "
                              f"checkpoint's ({run_dir})")
        matrices = {t.name: ConfusionMatrix(len(state["class_names"]), dataset.labels.ignore_index)
                    for t in members}
        scans = 0
        dataset.set_epoch(0)
        with torch.no_grad():
            for batch in dataset:
                pred = model(to_device(batch, device)).argmax(1).cpu()
                segment = batch["segment"]
                laser = batch["laser"].reshape(-1)
                if laser.shape[0] != segment.shape[0]:
                    raise RuntimeError(f"{name}: laser ({laser.shape[0]}) and labels ({segment.shape[0]}) are "
                                       "not per point alike")
                for t in members:
                    keep = slice(None) if t.laser is None else laser == t.laser
                    matrices[t.name].update(pred[keep], segment[keep])
                scans += len(batch["condition"])
        for t in members:
            out[t.name] = {**matrices[t.name].summary(state["class_names"]), "scans": scans,
                           "target": t.to_dict()}
    return out


def trainer_fingerprint() -> str:
    """What trained a run: a hash of the trainer's code (training/*.py but this runner), so a page can say
    when its runs were made by different versions of it."""
    import hashlib

    digest = hashlib.sha256()
    for path in sorted(Path(__file__).parent.glob("*.py")):
        if path.name != "experiments.py":
            digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()[:12]


def run_one(config_path: Path, run_dir: Path, targets: list[Target], score_build: str | None) -> dict:
    """Train one run (the trainer's ``cola-etl train`` code) and score it; writes RUN_DIR/scores.json."""
    from .train import train_command

    started = time.time()
    code = trainer_fingerprint()
    if not (run_dir / "report.json").is_file():
        train_command(config_path, run_dir, progress=False)
    trained = time.time() - started
    report = json.loads((run_dir / "report.json").read_text())
    config = tomllib.loads(config_path.read_text())
    build = score_build or config["build"]
    scores = score(run_dir, build, targets) if targets else {}
    out = {"format": RESULTS_FORMAT, "train_seconds": trained, "score_seconds": time.time() - started - trained,
           "build": build, "scores": scores, "validation": report.get("validation"), "trainer_code": code}
    (run_dir / "scores.json").write_text(json.dumps(out, indent=1))
    return out


# ------------------------------------------------------------------------------------------ running


def run_all(profile_path: Path, runs_root: Path, data: str | None = None, only: Sequence[str] = (),
            jobs: int | None = None, docs: Path = DOCS, log: Callable[[str], None] = print) -> Path:
    """Build (or take ``data``), run every planned run not yet done, copy the JSON, render the page."""
    profile = _read_toml(profile_path)
    design = _read_toml(DESIGN)
    name = profile["profile"]
    out = runs_root / name
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    load_before = os.getloadavg()  # the machine may be shared: the wall time is read against it
    build = data or demo_build(profile, out, log)
    build_seconds = time.time() - started
    raw = None if data else out / "raw"
    wants_s2s = not only or any(o.startswith("s2s") for o in only)  # the share builds only where used
    shares = fraction_builds(profile, out, raw, log) if wants_s2s else {}
    runs = plan(profile, design, build, shares)
    if only:
        runs = [r for r in runs if r.id in only or r.family in only]
    by_id = {r.id: r for r in runs}
    done: set[str] = set()
    pending = list(runs)
    active: dict[str, tuple[subprocess.Popen, float]] = {}
    width = int(jobs or profile["train"].get("jobs", 1))
    failures: list[str] = []

    def launch(run: Run) -> None:
        run_dir = out / run.id
        run_dir.mkdir(parents=True, exist_ok=True)
        cfg = json.loads(json.dumps(run.config))
        ref = cfg["finetune"]["checkpoint"]
        if ref.startswith("@"):
            cfg["finetune"]["checkpoint"] = str(out / ref[1:] / "checkpoints" / "last.pt")
        config = run_dir / "experiment-config.toml"
        config.write_text(_toml(cfg))
        spec = {"targets": [t.to_dict() for t in run.targets], "score_build": run.facts.get("score_build")}
        (run_dir / "experiment-run.json").write_text(json.dumps(spec, indent=1))
        cmd = [sys.executable, "-m", "cola_etl.training.experiments", "one", str(config), str(run_dir),
               "--spec", str(run_dir / "experiment-run.json")]
        logf = (run_dir / "experiment.log").open("w")
        env = {**os.environ, "OMP_NUM_THREADS": str(profile["train"].get("threads", 1) or 1)}
        active[run.id] = (subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env), time.time())
        log(f"[{time.time() - started:7.1f}s] start {run.id}")

    while pending or active:
        for run in list(pending):
            if len(active) >= width:
                break
            if run.after and run.after in by_id and run.after not in done:
                continue
            pending.remove(run)
            if run.facts.get("alias_of"):  # the same training as another run: its scores, under this name
                done.add(run.id)
                continue
            launch(run)
        time.sleep(0.5)
        for run_id, (proc, t0) in list(active.items()):
            if proc.poll() is None:
                continue
            del active[run_id]
            if proc.returncode != 0:
                failures.append(run_id)
                log(f"[{time.time() - started:7.1f}s] FAILED {run_id} (see {out / run_id / 'experiment.log'})")
                pending = [r for r in pending if r.after != run_id]
            else:
                log(f"[{time.time() - started:7.1f}s] done  {run_id} ({time.time() - t0:.0f} s)")
            done.add(run_id)
    total = time.time() - started
    import resource

    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    results = collect(out, runs, docs / "experiments" / name)
    meta = {"profile": name, "profile_file": str(profile_path.relative_to(ROOT) if profile_path.is_absolute()
                                                 and ROOT in profile_path.parents else profile_path),
            "profile_settings": profile, "build": build if data else "demo", "build_seconds": build_seconds,
            "wall_seconds": total, "cpu_seconds": children.ru_utime + children.ru_stime,
            "load_average": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
            "failures": failures, "machine": _machine(), "runs": [r.id for r in runs],
            "command": f"python -m cola_etl.training.experiments run {profile_path}"
                       + (f" --data {data}" if data else "")}
    (results / "suite.json").write_text(json.dumps(meta, indent=1))
    render(docs)
    if failures:
        raise RuntimeError(f"runs failed: {', '.join(failures)}")
    return results


def _toml(data: Mapping) -> str:
    from .config import parse_config

    return parse_config(data, "experiment run").to_toml()


def _machine() -> str:
    import platform

    import torch

    cpu = ""
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU"
    return f"{platform.machine()} {cpu or platform.processor()}, {os.cpu_count()} cores visible, {device}, " \
           f"torch {torch.__version__}"


def collect(out: Path, runs: Sequence[Run], results: Path) -> Path:
    """Copy each run's small JSON (report, scores, the config as run) into ``results``: what render reads."""
    results.mkdir(parents=True, exist_ok=True)
    for run in runs:
        source = out / run.facts["alias_of"] if run.facts.get("alias_of") else out / run.id
        scores = source / "scores.json"
        if not scores.is_file() or not (source / "report.json").is_file():
            continue
        report = json.loads((source / "report.json").read_text())
        report.pop("checkpoint", None)
        report.pop("curves", None)
        metrics = source / "metrics.jsonl"
        curve = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()] \
            if metrics.is_file() else []
        record = {"format": RESULTS_FORMAT, "id": run.id, "family": run.family, "setting": run.setting,
                  "facts": run.facts, "sources": run.config.get("train", {}).get("datasets")
                  or report.get("sources"), "report": report, **json.loads(scores.read_text()),
                  "loss_curve": [[r["step"], r["loss"]] for r in curve if "loss" in r]}
        (results / f"{run.id}.json").write_text(json.dumps(record, indent=1))
    return results


# ------------------------------------------------------------------------------------------ render


def _load(results: Path) -> tuple[dict, dict[str, dict]]:
    suite = json.loads((results / "suite.json").read_text()) if (results / "suite.json").is_file() else {}
    runs = {p.stem: json.loads(p.read_text()) for p in sorted(results.glob("*.json")) if p.name != "suite.json"}
    return suite, runs


def _pct_str(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _miou(run: Mapping, target: str) -> float | None:
    entry = run.get("scores", {}).get(target)
    return None if entry is None else entry["miou"]


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def render(docs: Path = DOCS) -> Path:
    """docs/experiments.md (and its PNGs) from docs/experiments/<profile>/*.json alone."""
    root = docs / "experiments"
    profiles = sorted(p for p in root.iterdir() if p.is_dir() and (p / "suite.json").is_file()) \
        if root.is_dir() else []
    parts = [_HEADER]
    for results in profiles:
        parts.append(_render_profile(results, docs))
    if not profiles:
        parts.append("No profile has been run yet: `make experiments-quick`.\n")
    parts.append(_FOOTER)
    page = docs / "experiments.md"
    page.write_text("\n".join(parts))
    return page


def _render_profile(results: Path, docs: Path) -> str:
    suite, runs = _load(results)
    name = suite["profile"]
    design = _read_toml(DESIGN)
    targets = list(design["targets"])
    held = list(design.get("held_in", {}))
    s = suite["profile_settings"]
    out = [f"## Profile `{name}`\n",
           f"- command: `{suite['command']}` ({s['profile'] if 'profile' in s else name} settings in "
           f"`{suite['profile_file']}`)",
           f"- machine: {suite['machine']}",
           f"- wall time: {suite['wall_seconds'] / 60:.1f} min in all, of which the demo build "
           f"{suite['build_seconds']:.0f} s (demo: {s['build']['sequences']} sequences x {s['build']['scans']} "
           f"scans per source, points scale {s['build']['points_scale']})" if suite["build"] == "demo" else
           f"- wall time: {suite['wall_seconds'] / 60:.1f} min on build `{suite['build']}`",
           f"- models: SRU-Net preset `{s['models']['srunet']}`, range-view preset `{s['models']['rangeview']}`;"
           f" {s['train']['steps']} steps of {s['train']['batch_size']} scans ({s['train']['finetune_steps']} "
           f"for a fine-tune), AdamW lr {s['train']['lr']}, cosine; {s['train']['jobs']} runs side by side "
           f"with {s['train']['threads']} torch thread(s) each",
           (f"- CPU time of the build and all runs: {suite['cpu_seconds'] / 60:.1f} min; 1-minute load average "
            f"{suite['load_average'][0]} at the start, {suite['load_average'][1]} at the end (other work "
            "shared the machine where it is above the cores used)" if "cpu_seconds" in suite else
            "- CPU time and load average: not recorded by this run"),
           _code_line(runs),
           f"- runs: {len(runs)} (JSON in `docs/experiments/{name}/`)"
           + (f"; FAILED: {', '.join(suite['failures'])}" if suite.get("failures") else ""), ""]
    out.append(_render_dg(runs, targets, held, results, docs, name))
    out.append(_render_beams(runs, targets, held))
    out.append(_render_transfer(runs, "s2s", design))
    out.append(_render_transfer(runs, "pt", design))
    out.append(_render_labels(runs, targets, held))
    return "\n".join(out) + "\n"


def _code_line(runs: Mapping[str, dict]) -> str:
    codes = {r.get("trainer_code") for r in runs.values()}
    if None in codes:
        return ("- trainer code version: not recorded by these runs (for this session's runs: the trainer "
                "of issue 13 was still being committed to while they ran, so later runs may have used a newer "
                "one; compare across families with care)")
    if len(codes) > 1:
        return f"- trainer code: {len(codes)} versions across these runs (it changed while they ran): compare with care"
    return f"- trainer code: one version for every run ({codes.pop()})"


def _render_dg(runs, targets, held, results: Path, docs: Path, name: str) -> str:
    dg = {k: v for k, v in runs.items() if v["family"] == "dg"}
    if not dg:
        return ""
    settings = list(dict.fromkeys(v["setting"] for v in dg.values()))
    seeds = sorted({v["facts"]["seed"] for v in dg.values()})
    header = ["trained on", *targets, "mean of targets", *(f"{h} (held-in)" for h in held)]
    rows, means = [], {}
    for setting in settings:
        per_seed = [next(v for v in dg.values() if v["setting"] == setting and v["facts"]["seed"] == s)
                    for s in seeds if any(v["setting"] == setting and v["facts"]["seed"] == s for v in dg.values())]
        cells = []
        target_means = []
        for t in [*targets, None, *held]:
            if t is None:
                vals = [np.mean([_miou(r, x) for x in targets if _miou(r, x) is not None]) for r in per_seed]
                target_means = vals
            else:
                vals = [_miou(r, t) for r in per_seed]
            shown = " / ".join(_pct_str(v) for v in vals)
            finite = [v for v in vals if v is not None]
            if len(finite) > 1:
                shown += f" (mean {100 * np.mean(finite):.1f}, spread {100 * (max(finite) - min(finite)):.1f})"
            cells.append(shown)
        means[setting] = target_means
        rows.append([setting, *cells])
    text = ["### COLA-DG: one source against all training sources (COLA-7, intensity dropped)\n",
            f"mIoU % on the held-out targets, every scan of each; seeds {' / '.join(map(str, seeds))}, "
            "(mean, spread = max - min over seeds).\n", _table(header, rows), ""]
    if len(settings) == 2:
        single, multi = settings
        deltas = []
        for t in targets:
            a = [_miou(v, t) for v in dg.values() if v["setting"] == single]
            b = [_miou(v, t) for v in dg.values() if v["setting"] == multi]
            if all(x is not None for x in a + b):
                deltas.append((t, 100 * (np.mean(b) - np.mean(a))))
        ahead = [t for t, d in deltas if d > 0]
        mean_delta = np.mean([d for _, d in deltas]) if deltas else float("nan")
        verdict, caveat = _direction([d for _, d in deltas], [t for t, _ in deltas])
        text.append("Multi-source minus single-source, mean over seeds: "
                    + ", ".join(f"{t} {d:+.1f}" for t, d in deltas)
                    + f"; ahead on {len(ahead)} of {len(deltas)} targets, {mean_delta:+.1f} on average. "
                    f"This run {verdict} the paper's direction (COLA-DG: multi-source better on unseen "
                    f"datasets, about +10 mIoU there){caveat}.\n")
        png = _plot_dg(dg, settings, targets, docs / "experiments" / name / "dg_targets.png")
        text.append(f"![per-target mIoU]({png.relative_to(docs).as_posix()})\n")
        curves = _plot_curves(dg, docs / "experiments" / name / "dg_loss.png")
        text.append(f"![training loss]({curves.relative_to(docs).as_posix()})\n")
    return "\n".join(text)


NO_CLEAR_GAIN = 1.0  # mIoU points: a mean gain below this is within the seed spread of these small runs


def _direction(deltas: Sequence[float], names: Sequence[str] = ()) -> tuple[str, str]:
    """(verb, caveat) of the verdict on the paper's direction (a gain) from the measured differences in
    mIoU points; ``names`` label them (targets), to say where a gain on average is not one everywhere."""
    mean = float(np.mean(deltas))
    if abs(mean) < NO_CLEAR_GAIN:
        return f"shows no clear difference (|mean| < {NO_CLEAR_GAIN:g}) and so does NOT reproduce", ""
    if mean < 0:
        return "does NOT reproduce", ""
    behind = [n for n, d in zip(names, deltas, strict=False) if d <= 0]
    if behind:
        return "reproduces on average", f"; not on {', '.join(behind)}"
    return "reproduces", ""


def _plot_dg(dg: Mapping, settings: Sequence[str], targets: Sequence[str], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.2))
    x = np.arange(len(targets))
    w = 0.8 / len(settings)
    for i, setting in enumerate(settings):
        vals = np.array([[_miou(v, t) or 0.0 for t in targets] for v in dg.values() if v["setting"] == setting])
        ax.bar(x + i * w - 0.4 + w / 2, 100 * vals.mean(0), w, yerr=100 * (vals.max(0) - vals.min(0)) / 2,
               label=setting, capsize=3)
    ax.set_xticks(x, targets)
    ax.set_ylabel("mIoU % (COLA-7)")
    ax.legend(fontsize=8)
    ax.set_title("COLA-DG on held-out targets (bars: mean over seeds, whiskers: half the spread)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _plot_curves(dg: Mapping, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3))
    for run_id, run in sorted(dg.items()):
        if run["loss_curve"]:
            steps, loss = zip(*run["loss_curve"], strict=True)
            ax.plot(steps, loss, label=run_id)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _render_beams(runs, targets, held) -> str:
    beams = {k: v for k, v in runs.items() if v["family"] == "beams"}
    if not beams:
        return ""
    header = ["model", "trained on", *targets, "mean of targets", *(f"{h} (held-in)" for h in held)]
    rows = []
    for run in beams.values():
        vals = [_miou(run, t) for t in targets]
        finite = [v for v in vals if v is not None]
        rows.append([run["facts"]["model"], run["setting"], *(_pct_str(v) for v in vals),
                     _pct_str(float(np.mean(finite)) if finite else None), *(_pct_str(_miou(run, h)) for h in held)])
    lines = []
    for model in dict.fromkeys(r["facts"]["model"] for r in beams.values()):
        mine = [r for r in beams.values() if r["facts"]["model"] == model]
        means = {}
        for run in mine:
            finite = [v for v in (_miou(run, t) for t in targets) if v is not None]
            means[run["setting"]] = 100 * float(np.mean(finite)) if finite else None
        base = means.get("SK")
        if base is not None:
            lines.append(f"{model}: mean over the targets against SK alone: "
                         + ", ".join(f"{k} {v - base:+.1f}" for k, v in means.items() if k != "SK" and v is not None)
                         + ".")
    return "\n".join(["### SemanticKITTI, + SK16, + SK16 + SK32 (COLA-7, intensity dropped), both models\n",
                      "mIoU % on the same held-out targets (seed 0). SK16 / SK32: `semantickitti@beams16` / "
                      "`@beams32`, the build's emulated copies.\n", _table(header, rows), "", " ".join(lines), ""])


def _render_transfer(runs, family: str, design: Mapping) -> str:
    rows_of = {k: v for k, v in runs.items() if v["family"] == family and v["facts"].get("role") != "pretrain"}
    if not rows_of:
        return ""
    spec = design[family]
    target = spec["target"]
    fractions = sorted({v["facts"]["fraction"] for v in rows_of.values()})
    settings = list(dict.fromkeys(v["setting"] for v in rows_of.values()))
    header = ["start", *(f"{f * 100:g}% of {target} train" for f in fractions)]
    rows = []
    for setting in settings:
        cells = []
        for f in fractions:
            run = next((v for v in rows_of.values() if v["setting"] == setting and v["facts"]["fraction"] == f), None)
            cells.append(_pct_str(_miou(run, target)) if run else "-")
        rows.append([setting, *cells])
    if family == "s2s":
        title = (f"### COLA-S2S: pre-trained on {' + '.join(spec['pretrain'])} ({spec['pretrain_label_set']}), "
                 f"fine-tuned on {target} ({spec['label_set']} labels)\n")
    else:
        title = (f"### COLA-PT: pre-trained without {target} on {' + '.join(spec['pretrain'])} "
                 f"({spec['pretrain_label_set']}), fine-tuned on {target} ({spec['label_set']} labels)\n")
    note = (f"mIoU % on {target} {'/'.join(spec['score']['splits'])} ({spec['label_set']} classes); a "
            "fine-tune starts from the pre-trained weights with a new head and trains `finetune_steps`.\n")
    return "\n".join([title, note, _table(header, rows), "", _transfer_verdict(rows_of, family, target), ""])


def _transfer_verdict(rows_of: Mapping, family: str, target: str) -> str:
    """Pre-trained minus scratch per share, from the numbers (the paper: S2S +5.3, PT +12 mIoU)."""
    def value(setting: str, fraction: float) -> float | None:
        run = next((v for v in rows_of.values() if v["setting"] == setting and v["facts"]["fraction"] == fraction),
                   None)
        return None if run is None else _miou(run, target)

    pretrained = next((v["setting"] for v in rows_of.values() if v["setting"].startswith("COLA")), None)
    if pretrained is None:
        return ""
    deltas = []
    for fraction in sorted({v["facts"]["fraction"] for v in rows_of.values()}):
        a, b = value(pretrained, fraction), value("from scratch", fraction)
        if a is not None and b is not None:
            deltas.append((fraction, 100 * (a - b)))
    if not deltas:
        return ""
    paper = "+5.3 mIoU (COLA-S2S)" if family == "s2s" else "+12 mIoU (COLA-PT)"
    gain = np.mean([d for _, d in deltas])
    verdict, caveat = _direction([d for _, d in deltas])
    text = (f"{pretrained} minus from scratch: " + ", ".join(f"{f * 100:g}% {d:+.1f}" for f, d in deltas)
            + f" (mean {gain:+.1f}). This run {verdict} the paper's direction ({paper}){caveat}.")
    single = [v for v in rows_of.values() if v["setting"].startswith("pre-trained on")]
    if single:
        a, b = value(pretrained, 1.0), _miou(single[0], target)
        if a is not None and b is not None:
            text += f" Against {single[0]['setting']}: {100 * (a - b):+.1f}."
    return text


def _render_labels(runs, targets, held) -> str:
    lab = {k: v for k, v in runs.items() if v["family"] == "labels"}
    dg7 = [v for v in runs.values() if v["family"] == "dg" and v["facts"].get("seed") == 0
           and len(v.get("sources") or []) > 1]
    if not lab:
        return ""
    rows = []
    for run in [*dg7, *lab.values()]:
        label_set = run["facts"].get("label_set", "cola7")
        if run["scores"]:
            vals = [_miou(run, t) for t in targets] + [_miou(run, h) for h in held]
            rows.append([label_set, "targets", *(_pct_str(v) for v in vals), "-"])
        else:
            val = run.get("validation") or {}
            rows.append([label_set, "validation only", *(["-"] * (len(targets) + len(held))),
                         _pct_str((val.get("overall") or {}).get("miou"))])
    header = ["label set", "scored on", *targets, *(f"{h} (held-in)" for h in held),
              "training sources' val (trainer)"]
    return "\n".join(["### Label sets on the DG multi-source setting\n",
                      "mIoU % over each label set's own classes (so columns of different label sets count "
                      "different classes). union / intersection / multihead have no classes shared with an "
                      "unseen target, so they are scored on the training sources' validation scans only.\n",
                      _table(header, rows), ""])


_HEADER = """# The COLA experiments in miniature

Rendered by `python -m cola_etl.training.experiments render` from the runs' JSON in
`docs/experiments/<profile>/` (each run's trainer `report.json` less checkpoints, plus its scores):
nothing below is typed in. `make experiments-quick` (sized for <= 15 min on 2 unshared cores) and
`make experiments` (the full CPU suite, sized for <= 90 min) rebuild the demo, train every run, score it
and re-render this page (each profile's section says the wall time it measured, and on what);
`configs/experiments/gpu.toml` is the full-size profile for a GPU and a real build. The design (which
sources, which targets) is `configs/experiments/cola.toml`; every run's training config is written as
`RUN_DIR/experiment-config.toml` and trains alone with `cola-etl train`.

Scoring: one confusion matrix over every scan of a target (`training/metrics.py`, as `cola-etl eval`),
ignore points dropped, IoU = TP / (TP + FP + FN), mIoU over the classes present in the target. Panda64 and
PandaFF are PandaSet's points with `laser == 0` (Pandar64) and `laser == 1` (PandarGT).
"""

_FOOTER = """## Where the demo world does not reproduce the paper, and why we think so

The verdict lines above are computed from the numbers. Where a direction is not reproduced, these are
the demo world's known limits (see docs/demo_world.md for how its sources differ):

- Scale and convergence. The paper trains full-size networks to convergence on tens of thousands of
  scans; the quick profile trains a 0.25-width SRU-Net for tens of steps on a few dozen scans, so runs
  are far from converged and the seed spread is of the same size as the effects. More sources then
  means each is seen less often, not more data seen: the single-source run sees more SemanticKITTI
  steps, which favours it on the held-in column and on targets that look like SemanticKITTI.
- The world is one procedural street generator. Every source shares the same primitive shapes, the same
  world classes and the same materials; the domain gaps are the sensor (beams, vertical FOV, ring order,
  azimuth density), mounting height, scene style (suburban / urban / campus / mixed), ego speed and each
  dataset's label vocabulary. Real datasets also differ in object shapes, cities, clutter, weather and
  annotation policy, which is where multi-source training earns most of its gain.
- Intensity is dropped (as the paper's DG setting), so the demo's per-dataset intensity units do not
  enter; the remaining gap between training sources is mostly beam pattern and scene layout.
- Fine-tuning budgets (S2S / PT) are a fixed number of steps. In the quick profile a fine-tune is 20
  steps on the target's fine vocabulary (about 20 classes for SemanticKITTI, 14 for nuScenes): far too
  few for either start to learn the rare classes, so both score near the frequent classes only and the
  pre-trained start has little room to show; with a 1-scan share both also overfit that scan. The full
  profile gives 150 fine-tune steps; the GPU profile 10000.
- One seed for everything but the DG headline: differences of a few points outside the DG table are
  within what a second seed moves the DG runs by (the spread column).
"""


# --------------------------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cola_etl.training.experiments", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="build (or --data), train and score every run, render the docs")
    run.add_argument("profile", type=Path)
    run.add_argument("--runs", type=Path, default=Path("runs/experiments"), help="where RUN_DIRs go")
    run.add_argument("--data", default=None, help="a build instead of the demo world")
    run.add_argument("--only", default="", help="run ids or families (dg,beams,s2s,pt,labels), comma-separated")
    run.add_argument("--jobs", type=int, default=None, help="runs side by side (default: the profile's)")
    run.add_argument("--docs", type=Path, default=DOCS, help="where experiments.md and its JSON go")
    one = sub.add_parser("one", help="(internal) train and score one run")
    one.add_argument("config", type=Path)
    one.add_argument("run_dir", type=Path)
    one.add_argument("--spec", type=Path, required=True)
    sub.add_parser("render", help="re-render docs/experiments.md from docs/experiments/*/*.json")
    args = parser.parse_args(argv)
    if args.command == "run":
        only = [o.strip() for o in args.only.split(",") if o.strip()]
        results = run_all(args.profile, args.runs, data=args.data, only=only, jobs=args.jobs, docs=args.docs)
        print(f"results: {results}; page: {args.docs / 'experiments.md'}")
    elif args.command == "one":
        spec = json.loads(args.spec.read_text())
        targets = [Target(t["name"], t["dataset"], list(t["splits"]), t.get("laser")) for t in spec["targets"]]
        run_one(args.config, args.run_dir, targets, spec.get("score_build"))
    else:
        print(render())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
