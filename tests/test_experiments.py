"""The experiment runner (training/experiments.py): its plan, the S2S share trees, scoring that agrees
with ``cola-etl eval``, and a page rendered from run JSON alone."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cola_etl.training import experiments as ex

PROFILES = Path(__file__).resolve().parent.parent / "configs" / "experiments"


def _profile(name: str) -> dict:
    return tomllib.loads((PROFILES / f"{name}.toml").read_text())


@pytest.mark.parametrize("name", ["quick", "full", "gpu"])
def test_plan_is_complete_and_ordered(name):
    pytest.importorskip("cola_etl.training.config", reason="the trainer (issue 13) is not there yet")
    from cola_etl.training.config import parse_config

    profile, design = _profile(name), tomllib.loads(ex.DESIGN.read_text())
    runs = ex.plan(profile, design, "BUILD", {0.01: "SHARE1", 0.1: "SHARE10"})
    ids = [r.id for r in runs]
    assert len(ids) == len(set(ids))
    position = {r.id: i for i, r in enumerate(runs)}
    for run in runs:
        if run.after:  # a fine-tune (or a re-scored alias) comes after the run it starts from
            assert position[run.after] < position[run.id], run.id
        if run.config:
            config = parse_config(run.config, run.id)  # every run is a valid `cola-etl train` config
            assert config.train.steps == (profile["train"]["finetune_steps"] if run.after
                                          else profile["train"]["steps"])
    dg = [r for r in runs if r.family == "dg"]
    assert len(dg) == 2 * len(profile["do"]["dg_seeds"])
    assert {tuple(r.config["train"]["datasets"]) for r in dg} == {
        ("semantickitti",), ("semantickitti", "kitti360", "nuscenes", "waymo")}
    assert all(r.config["train"]["drop_intensity"] and r.config["label_set"] == "cola7" for r in dg)
    assert {t.name for t in dg[0].targets} >= {"SemanticPOSS", "ParisLuco3D", "Panda64", "PandaFF"}
    assert {(t.dataset, t.laser) for t in dg[0].targets if t.name.startswith("Panda")} == {
        ("pandaset", 0), ("pandaset", 1)}
    s2s = [r for r in runs if r.family == "s2s" and r.after]
    assert {r.facts["fraction"] for r in s2s} == set(profile["do"]["s2s_fractions"])
    for run in s2s:  # shares below 100 % train on their share build, all are scored on the full one
        want = "BUILD" if run.facts["fraction"] == 1.0 else {0.01: "SHARE1", 0.1: "SHARE10"}[run.facts["fraction"]]
        assert run.config["build"] == want and run.facts["score_build"] == "BUILD"
        assert run.config["finetune"]["checkpoint"] == "@s2s-pretrain" and run.config["label_set"] == "fine"
    pt = [r for r in runs if r.family == "pt" and r.config["train"]["datasets"] == ["nuscenes"]]
    assert len(pt) == 3 and all("nuscenes" not in r.config["train"]["datasets"]
                                for r in runs if r.id == "pt-pretrain")


def test_gpu_profile_is_full_size_and_untouched_by_quick():
    quick, gpu = _profile("quick"), _profile("gpu")
    assert gpu["models"] == {"srunet": "paper", "rangeview": "rangeview"}
    assert gpu["train"]["steps"] > 10 * quick["train"]["steps"] and gpu["build"]["points_scale"] == 1.0


def _sk_tree(root: Path) -> None:
    from cola_etl.pipeline.native import NativeScan, semantickitti

    rng = np.random.default_rng(0)
    scans = [NativeScan(seq, f, rng.normal(0, 10, (50, 3)).astype(np.float32), np.zeros(50, np.float32),
                        np.full(50, 40, np.int32), timestamp_us=f * 100_000)
             for seq in ("00", "01", "08") for f in range(10)]
    semantickitti.write(root, scans)


def test_fraction_tree_takes_a_seeded_share_of_training_scans(tmp_path):
    _sk_tree(tmp_path / "sk")
    kept = ex.fraction_tree(tmp_path / "sk", tmp_path / "share", 0.1, seed=0)
    assert kept == 2  # 10 % of the 20 training scans (sequence 08 is validation)
    links = sorted((tmp_path / "share").rglob("*.bin"))
    assert len(links) == 2 and all(p.is_symlink() for p in links)
    assert not (tmp_path / "share" / "sequences" / "08").exists()
    labels = sorted((tmp_path / "share").rglob("*.label"))
    assert [p.stem for p in labels] == [p.stem for p in links]
    again = ex.fraction_tree(tmp_path / "sk", tmp_path / "share2", 0.1, seed=0)
    assert again == kept and sorted(p.relative_to(tmp_path / "share2") for p in (tmp_path / "share2").rglob("*.bin")) \
        == sorted(p.relative_to(tmp_path / "share") for p in links)
    assert ex.fraction_tree(tmp_path / "sk", tmp_path / "share3", 0.001, seed=0) == 1  # at least one scan


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    pytest.importorskip("cola_etl.training.train", reason="the trainer (issue 13) is not there yet")
    from typer.testing import CliRunner

    from cola_etl.pipeline.cli import app
    from cola_etl.training.train import train_command

    root = tmp_path_factory.mktemp("experiments")
    build = root / "cola"
    result = CliRunner().invoke(app, ["build", "--demo", "--out", str(build), "--demo-dir", str(root / "raw"),
                                      "--workers", "1", "--demo-only", "semantickitti,waymo", "--demo-scans", "1",
                                      "--demo-sequences", "2", "--demo-points-scale", "0.1"])
    assert result.exit_code == 0, result.output
    config = ex.train_config({"train": {"batch_size": 2, "lr": 0.01, "threads": 1}}, str(build),
                             ["semantickitti", "waymo"], label_set="cola7", seed=0, preset="tiny",
                             drop_intensity=True, steps=2)
    path = root / "run.toml"
    path.write_text(ex._toml(config))
    train_command(path, root / "run", progress=False)
    return build, root / "run"


def test_score_agrees_with_cola_etl_eval_and_splits_by_laser(trained, tmp_path):
    from cola_etl.training.evaluate import evaluate

    build, run = trained
    targets = [ex.Target("Waymo", "waymo", ["train", "val"]), ex.Target("TOP", "waymo", ["train", "val"], 1),
               ex.Target("others", "waymo", ["train", "val"], 2)]
    got = ex.score(run, str(build), targets)
    want = evaluate(run, str(build), datasets=["waymo"], split="train,val", plot=tmp_path / "cm.png")
    assert got["Waymo"]["miou"] == pytest.approx(want["overall"]["miou"], abs=1e-12)
    assert got["Waymo"]["points"] == want["overall"]["points"] > 0
    assert got["Waymo"]["iou"] == want["overall"]["iou"]
    # The laser targets count only their laser's labelled points: TOP (laser 1) holds Waymo's labels.
    assert 0 < got["TOP"]["points"] <= got["Waymo"]["points"]
    assert got["others"]["points"] < got["TOP"]["points"]
    assert got["TOP"]["target"]["laser"] == 1


def _run_json(run_id, family, setting, seed, scores, **facts):
    return {"format": ex.RESULTS_FORMAT, "id": run_id, "family": family, "setting": setting,
            "facts": {"seed": seed, **facts}, "sources": [], "report": {}, "validation": None,
            "scores": {k: {"miou": v} for k, v in scores.items()}, "loss_curve": [[1, 2.0], [2, 1.0]]}


def test_render_writes_the_tables_from_the_json_alone(tmp_path):
    results = tmp_path / "experiments" / "quick"
    results.mkdir(parents=True)
    profile = _profile("quick")
    (results / "suite.json").write_text(json.dumps({
        "profile": "quick", "profile_file": "configs/experiments/quick.toml", "profile_settings": profile,
        "build": "demo", "build_seconds": 60.0, "wall_seconds": 600.0, "failures": [], "machine": "test",
        "runs": [], "command": "python -m cola_etl.training.experiments run configs/experiments/quick.toml"}))
    single, multi = "SemanticKITTI only", "SK + KITTI-360 + nuScenes + Waymo"
    values = {(single, 0): 0.30, (single, 1): 0.20, (multi, 0): 0.41, (multi, 1): 0.35}
    for (setting, seed), v in values.items():
        scores = {"SemanticPOSS": v, "ParisLuco3D": v, "Panda64": v, "PandaFF": v, "SemanticKITTI": 0.5}
        run_id = f"dg-{ex._slug(setting)}-s{seed}"
        (results / f"{run_id}.json").write_text(json.dumps(_run_json(run_id, "dg", setting, seed, scores)))
    (results / "s2s-x.json").write_text(json.dumps(_run_json("s2s-x", "s2s", "from scratch", 0,
                                                             {"semantickitti": 0.123}, fraction=0.1)))
    page = ex.render(tmp_path).read_text()
    assert "| SemanticKITTI only | 30.0 / 20.0 (mean 25.0, spread 10.0)" in page
    assert "| SK + KITTI-360 + nuScenes + Waymo | 41.0 / 35.0 (mean 38.0, spread 6.0)" in page
    assert "ahead on 4 of 4 targets, +13.0 on average" in page and "reproduces the paper's direction" in page
    assert "| from scratch | 12.3 |" in page
    assert (results / "dg_targets.png").stat().st_size > 0 and (results / "dg_loss.png").stat().st_size > 0
