"""The benchmark harness runs and reports (a smoke test: benchmarks are never timed tests)."""

import json

from cola_etl.pipeline import bench


def test_bench_cases_report_ratios_and_write_results(tmp_path):
    results = bench.run(cases=("label_remap", "storage"), scans=2, out_json=tmp_path / "r.json",
                        out_md=tmp_path / "b.md", work=tmp_path, log=lambda _: None)
    names = {r.name for r in results}
    assert names == {"label_remap", "conversion_semantickitti", "storage"}
    payload = json.loads((tmp_path / "r.json").read_text())
    assert {c["name"] for c in payload["cases"]} == names
    for case in payload["cases"]:
        assert case["ratios"] and all(value > 0 for value in case["ratios"].values())
    table = (tmp_path / "b.md").read_text()
    assert "| storage |" in table and "<!-- analysis -->" in table


def test_floor_writes_the_contract_columns(tmp_path):
    from cola_etl.pipeline.native.semantickitti import write
    from cola_etl.schema.contract import point_schema

    write(tmp_path / "raw", bench.bench_scans(1))
    bench.floor_convert_kitti(tmp_path / "raw", tmp_path / "floor")
    import pyarrow.parquet as pq

    schema = pq.read_schema(tmp_path / "floor" / "floor.parquet")
    assert [f.name for f in schema] == [f.name for f in point_schema()]
