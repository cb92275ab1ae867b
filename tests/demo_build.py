"""One small multi-source build of the demo world (SemanticKITTI with its two beam variants, nuScenes,
Waymo), made once per test session with the project's own ``cola-etl build --demo``."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from cola_etl.pipeline.cli import app

SOURCES = "semantickitti,nuscenes,waymo"


def build_demo(root: Path, scans: int = 2) -> Path:
    out = root / "cola"
    if (out / "manifests" / "_build.json").is_file():
        return out
    result = CliRunner().invoke(app, ["build", "--demo", "--out", str(out), "--demo-dir", str(root / "raw"),
                                      "--workers", "1", "--demo-only", SOURCES, "--demo-scans", str(scans),
                                      "--demo-sequences", "1", "--demo-points-scale", "0.1"])
    if result.exit_code != 0:
        pytest.fail(f"cola-etl build --demo failed:\n{result.output}\n{result.exception!r}")
    return out
