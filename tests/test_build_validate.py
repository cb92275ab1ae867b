"""cola-etl validate on a build: each kind of damage is found and named (a clear list of what is wrong)."""

from __future__ import annotations

import json
import re
import shutil

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cola_etl.pipeline.build import build, parse_config
from cola_etl.pipeline.cli import app
from cola_etl.pipeline.validate import validate
from cola_etl.pipeline.writer import sha256_file
from tests.test_build import raw_trees


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("validate")
    roots = raw_trees(tmp / "raw", poss_scans=1)
    out = tmp / "cola"
    build(parse_config({"build": {"chunk_scans": 2}, "source": [
        {"dataset": "semantickitti", "root": str(roots["semantickitti"])},
        {"dataset": "semanticposs", "root": str(roots["semanticposs"])}]}), out)
    assert validate(out) == []
    return out


@pytest.fixture
def damaged(pristine, tmp_path):
    out = tmp_path / "cola"
    shutil.copytree(pristine, out)
    return out


def _manifest(out, dataset="semantickitti"):
    return out / "manifests" / f"{dataset}.json"


def _edit(out, change, dataset="semantickitti"):
    body = json.loads(_manifest(out, dataset).read_text())
    change(body)
    _manifest(out, dataset).write_text(json.dumps(body))


def _part(out, name="part-00-00000.parquet"):
    return out / "points" / "dataset=semantickitti" / name


def _reseal(out, path):
    """Record a rewritten part file's new sha256 in the manifest (so deeper checks are reached)."""
    relative = path.relative_to(out).as_posix()

    def change(body):
        for task in body["tasks"]:
            if task["points_file"] == relative:
                task["points_sha256"] = sha256_file(path)
    _edit(out, change)


def test_stray_copy_of_a_shard(damaged):
    shutil.copy(_part(damaged), _part(damaged, "part-extra.parquet"))
    assert any("part-extra.parquet: not listed in semantickitti.json" in p for p in validate(damaged))


def test_duplicate_scan_across_tasks(damaged):
    def change(body):
        copy = dict(body["tasks"][0], task="00-copy")
        body["tasks"].append(copy)
    _edit(damaged, change)
    problems = validate(damaged)
    assert any("scan 00/0 is in tasks 00-00000 and 00-copy (duplicate)" in p for p in problems)
    assert any("totals 4 scans" in p and "sum to 6" in p for p in problems)


def test_label_id_outside_the_map_and_schema_of_the_manifest(damaged):
    def change(body):
        del body["label_table_cola7"]["40"]
        body["schema_fingerprint"] = "0" * 16
    _edit(damaged, change)
    problems = validate(damaged)
    assert any("label ids outside the label map: [40]" in p for p in problems)
    assert any("written for schema 2/0000000000000000" in p for p in problems)


def test_two_scans_in_one_row_group(damaged):
    part = _part(damaged)
    table = pq.read_table(part)
    pq.write_table(table.replace_schema_metadata(pq.read_schema(part).metadata), part, row_group_size=1 << 30)
    _reseal(damaged, part)
    assert any("1 row groups and 2 index rows for 2 scans" in p and "one row group per scan" in p
               for p in validate(damaged))


def test_row_groups_out_of_index_order(damaged):
    part = _part(damaged)
    parquet = pq.ParquetFile(part)
    groups = [parquet.read_row_group(i) for i in range(parquet.metadata.num_row_groups)]
    with pq.ParquetWriter(part, parquet.schema_arrow) as writer:
        for group in reversed(groups):
            writer.write_table(group)
    _reseal(damaged, part)
    wrong = re.compile(r"row group 0 \(00/0\): "
                       r"(\d+ points, the scan index says \d+|holds scans \['00'\] / \[1\])")
    assert any(wrong.search(p) for p in validate(damaged))


def test_missing_manifest_missing_partition_and_missing_dataset(damaged):
    _manifest(damaged, "semanticposs").unlink()
    shutil.rmtree(damaged / "points" / "dataset=semantickitti")
    problems = validate(damaged)
    assert any("dataset=semanticposs: no manifest semanticposs.json" in p for p in problems)
    assert any("part-00-00000.parquet: listed in the manifest but missing" in p for p in problems)


def test_dataset_of_the_build_record_missing(damaged):
    _manifest(damaged, "semanticposs").unlink()
    shutil.rmtree(damaged / "points" / "dataset=semanticposs")
    shutil.rmtree(damaged / "scans" / "dataset=semanticposs")
    assert validate(damaged) == [f"{damaged}/manifests/_build.json: the build wrote dataset semanticposs, "
                                 "which is missing"]


def test_cli_lists_every_problem_and_exits_1(damaged):
    shutil.copy(_part(damaged), _part(damaged, "part-extra.parquet"))
    data = bytearray(_part(damaged).read_bytes())
    data[len(data) // 2] ^= 1
    _part(damaged).write_bytes(bytes(data))
    result = CliRunner().invoke(app, ["validate", str(damaged)])
    assert result.exit_code == 1
    assert "checksum differs from the manifest" in result.output
    assert "not listed in semantickitti.json" in result.output and "2 problem(s) found" in result.output


def _rewrite_columns(out, part, change):
    parquet = pq.ParquetFile(part)
    metadata = parquet.schema_arrow.metadata
    groups = [change(parquet.read_row_group(i)) for i in range(parquet.metadata.num_row_groups)]
    with pq.ParquetWriter(part, groups[0].schema.with_metadata(metadata)) as writer:
        for group in groups:
            writer.write_table(group.replace_schema_metadata(metadata))
    _reseal(out, part)


def test_points_file_with_its_columns_out_of_order(damaged):
    """One schema for a whole build is one column order too (HF datasets merges files by position)."""
    part = _part(damaged)
    _rewrite_columns(damaged, part, lambda table: table.select(list(reversed(table.column_names))))
    assert any(p.startswith(f"{part}: columns in the order ") for p in validate(damaged))


def test_points_file_with_a_column_the_schema_lacks(damaged):
    part = _part(damaged)
    _rewrite_columns(damaged, part, lambda table: table.append_column("colour", table.column("label")))
    assert any(p == f"{part}: column(s) 'colour' not in schema 2" for p in validate(damaged))
