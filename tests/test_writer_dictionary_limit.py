"""The intensity dictionary stops at writer.DICTIONARY_PAGE_BYTES: a near-unique intensity (Waymo's tanh)
is not hashed whole into a dictionary as large as the data, a quantised one (KITTI's ~100 values) stays
dictionary-encoded, and the values read back are the values written either way."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq

from cola_etl.pipeline.writer import DICTIONARY_PAGE_BYTES, PointBatch, TaskWriter


def _write(tmp_path, intensity: np.ndarray) -> pq.ParquetFile:
    n = intensity.size
    rng = np.random.default_rng(0)
    columns = {"x": rng.normal(size=n).astype(np.float32), "y": rng.normal(size=n).astype(np.float32),
               "z": rng.normal(size=n).astype(np.float32), "intensity": intensity, "ring": np.zeros(n, np.int16),
               "time": None, "laser": np.zeros(n, np.uint8), "label": np.zeros(n, np.int32),
               "instance": np.zeros(n, np.int32), "coarse": np.zeros(n, np.uint8)}
    writer = TaskWriter(tmp_path, "semantickitti", "00-00000", "v1")
    writer.add(PointBatch("00", 0, columns), {"split": "train", "sensor": "HDL-64E", "timestamp_us": None,
                                              "pose": None, "ring_method": "none", "source_path": "x.bin",
                                              "intensity_rule": "", "labelled_share": 0.0, "extra": "{}"})
    writer.commit()
    return pq.ParquetFile(writer.points_path)


def _dictionary_bytes(pf: pq.ParquetFile) -> int:
    chunk = pf.metadata.row_group(0).column(pf.schema_arrow.get_field_index("intensity"))
    assert chunk.has_dictionary_page
    return chunk.data_page_offset - chunk.dictionary_page_offset


def test_a_near_unique_intensity_stops_its_dictionary_at_the_limit(tmp_path):
    values = np.tanh(np.random.default_rng(1).uniform(0, 3, 200_000)).astype(np.float32)  # ~all distinct
    pf = _write(tmp_path / "unique", values)
    # the limit is checked after each small batch of values is added: one batch (a few KiB) may pass it
    assert _dictionary_bytes(pf) <= DICTIONARY_PAGE_BYTES + (16 << 10)
    np.testing.assert_array_equal(pf.read().column("intensity").to_numpy(), values)


def test_a_quantised_intensity_stays_a_small_dictionary(tmp_path):
    values = (np.random.default_rng(2).integers(0, 100, 120_000) / 100).astype(np.float32)
    pf = _write(tmp_path / "quantised", values)
    assert _dictionary_bytes(pf) <= 100 * 4 + 64
    np.testing.assert_array_equal(pf.read().column("intensity").to_numpy(), values)
