"""The commit protocol on an object store (a local moto S3 server, as tests/test_s3.py): a failed
``build --overwrite`` leaves the store's committed data as it was; the re-run stages, then commits."""

from __future__ import annotations

import hashlib

import pytest

from cola_etl.pipeline.build import build, parse_config
from cola_etl.pipeline.storage import filesystem
from cola_etl.pipeline.validate import validate
from cola_etl.schema.errors import BadInputError
from tests.test_commit import sk, truncate

pytest.importorskip("s3fs")
pytest.importorskip("moto.server")
from tests.test_s3 import bucket, s3_endpoint  # noqa: E402, F401  (the fixtures)


def _live(fs, base: str) -> dict[str, str]:
    files = [p for kind in ("points", "scans", "manifests") for p in fs.find(f"{base}/{kind}")]
    return {p[len(base):]: hashlib.sha256(fs.cat_file(p)).hexdigest() for p in files
            if not p.endswith(("_build.json", ".lock"))}


def test_a_failed_overwrite_on_s3_keeps_the_committed_data(tmp_path, bucket):  # noqa: F811
    raw = sk(tmp_path / "raw", {"00": range(2), "08": range(2)})
    config = parse_config({"build": {"chunk_scans": 1}, "source": [
        {"dataset": "semantickitti", "root": str(raw)}]})
    url = f"s3://{bucket}/cola"
    build(config, url)
    fs, base = filesystem(url)
    before = _live(fs, base)
    sk(raw, {"00": range(3)})
    truncate(sk(raw, {"01": range(1)}), "01", 0)
    with pytest.raises(BadInputError, match="01/velodyne/000000.bin"):
        build(config, url, overwrite=True)
    assert _live(fs, base) == before and validate(url) == []
    assert fs.find(f"{base}/.staging/semantickitti/tasks")  # the good tasks wait there, invisible
    sk(raw, {"01": range(1)})
    again = build(config, url, overwrite=True)
    assert again.datasets["semantickitti"].scans == 6 and validate(url) == []
    assert again.datasets["semantickitti"].tasks_resumed >= 1  # staged by the failed run
    assert not fs.exists(f"{base}/.staging/semantickitti")


def test_an_s3_lock_of_a_gone_holder_on_this_host_or_empty_is_taken_over(tmp_path, bucket):  # noqa: F811
    import socket

    raw = sk(tmp_path / "raw", {"00": range(1)})
    config = parse_config({"source": [{"dataset": "semantickitti", "root": str(raw)}]})
    url = f"s3://{bucket}/cola"
    fs, base = filesystem(url)
    for holder in (f"pid 999999999 on {socket.gethostname()}", ""):
        fs.pipe(f"{base}/manifests/.build.lock", holder.encode())
        assert build(config, url).datasets["semantickitti"].scans == 1
        assert not fs.exists(f"{base}/manifests/.build.lock")
