"""Builds into an object store: a local S3 server (moto's server mode) started here on 127.0.0.1.

Nothing leaves loopback: the endpoint is the local server, the credentials are dummies.
"""

from __future__ import annotations

import json
import socket

import numpy as np
import pyarrow.dataset as pads
import pytest
from typer.testing import CliRunner

from cola_etl.pipeline import stats
from cola_etl.pipeline.build import build, parse_config
from cola_etl.pipeline.cli import app
from cola_etl.pipeline.storage import arrow_filesystem, filesystem
from cola_etl.pipeline.validate import validate
from cola_etl.schema.errors import BuildLockedError
from tests.test_build import fingerprint, raw_trees

pytest.importorskip("s3fs")
moto_server = pytest.importorskip("moto.server")


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def s3_endpoint():
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=_free_port(), verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def bucket(s3_endpoint, monkeypatch, request):
    for key, value in {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
                       "AWS_SESSION_TOKEN": "testing", "AWS_DEFAULT_REGION": "us-east-1",
                       "AWS_ENDPOINT_URL": s3_endpoint}.items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("AWS_PROFILE", raising=False)
    name = "cola-" + request.node.name.replace("_", "-")[:40].lower()
    fs, _ = filesystem(f"s3://{name}")
    fs.mkdir(name)
    return name


def _config(roots):
    return parse_config({"build": {"chunk_scans": 2}, "source": [
        {"dataset": "semantickitti", "root": str(roots["semantickitti"]), "emulate": ["beams32"]},
        {"dataset": "semanticposs", "root": str(roots["semanticposs"])}]})


def test_build_into_s3_round_trips_and_equals_a_local_build(tmp_path, bucket):
    roots = raw_trees(tmp_path / "raw", poss_scans=1)
    local = build(_config(roots), tmp_path / "local")
    url = f"s3://{bucket}/cola"
    remote = build(_config(roots), url)
    assert {k: v.points for k, v in remote.datasets.items()} == \
        {k: v.points for k, v in local.datasets.items()}
    assert validate(url) == []

    fs, base = filesystem(url)
    staged = tmp_path / "fetched"
    fs.get(f"{base}/manifests", str(staged / "manifests"), recursive=True)
    assert fingerprint(staged) == fingerprint(tmp_path / "local")  # same files, byte for byte (sha256)
    assert not fs.exists(f"{base}/manifests/.build.lock")

    # Reading the shards back from the store by the contract alone (pyarrow.dataset over fsspec).
    points = pads.dataset(f"{base}/points", filesystem=arrow_filesystem(fs), format="parquet",
                          partitioning="hive").to_table(columns=["dataset", "coarse"])
    mine = pads.dataset(tmp_path / "local" / "points", format="parquet", partitioning="hive").to_table(
        columns=["dataset", "coarse"])
    for table in (points, mine):
        assert table.num_rows == local.points
    np.testing.assert_array_equal(np.bincount(points["coarse"].to_numpy(), minlength=256),
                                  np.bincount(mine["coarse"].to_numpy(), minlength=256))
    assert stats.compute(url) == stats.compute(tmp_path / "local")

    again = build(_config(roots), url)  # a re-run resumes every task from the store's records
    assert all(r.tasks_resumed == r.tasks for r in again.datasets.values())

    fs.rm(f"{base}/points/dataset=semanticposs/part-02-00000.parquet")
    assert any("part-02-00000.parquet: listed in the manifest but missing" in p for p in validate(url))


def test_s3_resume_redoes_only_uncommitted_tasks_and_the_lock_refuses(tmp_path, bucket):
    roots = raw_trees(tmp_path / "raw", sk_scans=2, poss_scans=1)
    config = parse_config({"build": {"chunk_scans": 1}, "source": [
        {"dataset": "semantickitti", "root": str(roots["semantickitti"])}]})
    url = f"s3://{bucket}/cola"
    first = build(config, url)
    fs, base = filesystem(url)
    # A committed part lost (or truncated) in the store: resume checks sizes and checksums, redoes it.
    fs.rm(f"{base}/points/dataset=semantickitti/part-08-00001.parquet")
    again = build(config, url)
    assert again.datasets["semantickitti"].tasks_resumed == first.datasets["semantickitti"].tasks - 1
    assert validate(url) == []

    fs.pipe(f"{base}/manifests/.build.lock", b"pid 1 on elsewhere")
    with pytest.raises(BuildLockedError, match="pid 1 on elsewhere; if no build is running"):
        build(config, url)


def test_cli_build_validate_and_stats_with_an_s3_url(tmp_path, bucket):
    roots = raw_trees(tmp_path / "raw", sk_scans=1, poss_scans=1)
    source = f'[[source]]\ndataset = "semanticposs"\nroot = "{roots["semanticposs"]}"\n'
    (tmp_path / "cola.toml").write_text(source)
    url = f"s3://{bucket}/cola"
    result = CliRunner().invoke(app, ["build", str(tmp_path / "cola.toml"), "--out", url])
    assert result.exit_code == 0, result.output
    assert f"{url}: valid" in result.output and "semanticposs" in result.output
    assert CliRunner().invoke(app, ["validate", url]).exit_code == 0
    body = json.loads(CliRunner().invoke(app, ["stats", url, "--json"]).stdout)
    assert body["datasets"]["semanticposs"]["all"]["scans"] == 1
