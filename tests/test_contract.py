"""The schema is pinned: a change to the contract must bump SCHEMA_VERSION and add a golden file."""

import json
from pathlib import Path

import pyarrow as pa
import pytest

from cola_etl.schema.contract import (
    POINT_COLUMNS,
    READABLE_SCHEMAS,
    SCAN_COLUMNS,
    SCHEMA_VERSION,
    SOURCE_POINT_COLUMNS,
    _declaration,
    file_metadata,
    point_schema,
    read_file_metadata,
    scan_schema,
    schema_fingerprint,
)

GOLDEN = Path(__file__).parent / "golden"


def test_declaration_matches_golden():
    golden = json.loads((GOLDEN / "schema_v2.json").read_text())
    assert golden.pop("fingerprint") == schema_fingerprint()
    assert golden == _declaration()
    assert SCHEMA_VERSION == 2


def test_readable_old_versions_are_their_golden_fingerprints():
    for version, fingerprint in READABLE_SCHEMAS.items():
        assert json.loads((GOLDEN / f"schema_v{version}.json").read_text())["fingerprint"] == fingerprint


def test_one_schema_for_every_source():
    """dataset first, the core columns, then every source's own columns (nullable), for any source."""
    waymo_extras = (pa.field("return_index", pa.uint8(), nullable=False), pa.field("elongation", pa.float32()))
    assert point_schema() == point_schema(waymo_extras)
    assert point_schema().names == (["dataset"] + [c.name for c in POINT_COLUMNS]
                                    + [c.name for c in SOURCE_POINT_COLUMNS])
    assert point_schema().field("dataset").type == pa.string()  # plain: a dictionary breaks hive merging
    assert all(point_schema().field(c.name).nullable for c in SOURCE_POINT_COLUMNS)
    assert scan_schema().names[0] == "dataset"


def test_an_undeclared_source_column_is_refused():
    with pytest.raises(ValueError, match="SOURCE_POINT_COLUMNS"):
        point_schema((pa.field("reflectivity", pa.float32()),))
    with pytest.raises(ValueError, match="return_index"):
        point_schema((pa.field("return_index", pa.int32()),))


def test_point_columns_are_the_contract():
    expected = [("sequence", pa.string()), ("frame", pa.int32()), ("x", pa.float32()), ("y", pa.float32()),
                ("z", pa.float32()), ("intensity", pa.float32()), ("ring", pa.int16()), ("time", pa.float32()),
                ("laser", pa.uint8()), ("label", pa.int32()), ("instance", pa.int32()), ("coarse", pa.uint8())]
    assert [(c.name, c.type) for c in POINT_COLUMNS] == expected
    nullable = {c.name for c in POINT_COLUMNS if c.nullable}
    assert nullable == {"intensity", "time"}


def test_scan_columns_include_the_contract():
    types = {c.name: c.type for c in SCAN_COLUMNS}
    for name, kind in [("sequence", pa.string()), ("frame", pa.int32()), ("split", pa.string()),
                       ("sensor", pa.string()), ("n_points", pa.int64()), ("timestamp_us", pa.int64()),
                       ("pose", pa.list_(pa.float64(), 16)), ("ring_method", pa.string()),
                       ("file", pa.string()), ("row_group", pa.int32()), ("source_path", pa.string())]:
        assert types[name] == kind, name


def test_file_metadata_round_trip():
    schema = point_schema().with_metadata(file_metadata("semantickitti", "semantickitti:1:abc:default"))
    meta = read_file_metadata(schema.metadata)
    assert meta["schema_version"] == SCHEMA_VERSION
    assert meta["schema_fingerprint"] == schema_fingerprint()
    assert meta["dataset"] == "semantickitti"
    assert meta["label_map_version"] == "semantickitti:1:abc:default"
