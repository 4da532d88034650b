"""The core benchmark runs and reports what it promises (tiny sizes)."""

import json

from drake_grasp.core import bench


def test_run_core_benchmark_rows():
    rows = bench.run_core_benchmark(n_query=50, n_known=(200, 2000), repeats=1, seed=0)
    # layouts x sizes x (truncated, dense, capped K=64), plus the symmetric can-like model's
    # truncated and dense rows (the capped variant is not defined for symmetric models).
    assert len(rows) == 2 * 2 * 3 + 2
    for r in rows:
        assert {"n_query", "n_known", "method", "median_s", "layout"} <= set(r)
        assert r["median_s"] > 0 and r["n_query"] == 50
        assert r["cpu_median_s"] > 0 and "load1" in r
    trunc = [r for r in rows if r["method"] == "truncated"]
    assert all(r["max_abs_diff"] < 1e-3 and r["pairs_per_query"] > 0 for r in trunc)
    assert "| object |" in bench.format_table(rows)
    # The CLI may write the rows to JSON: plain floats, ints and strings only.
    assert json.loads(json.dumps(rows)) == rows
    capped = [r for r in rows if r["method"].startswith("capped")]
    assert len(capped) == 4 and all(r["max_neighbors"] == 64 for r in capped)
    for r in capped:  # the truncated path never has more than 64 pairs here: exact
        assert r["max_abs_diff"] <= r["max_bound"] + 1e-12 and r["reference"] == "truncated"
    sym = [r for r in rows if r["layout"] == "can (symmetric)"]
    assert [r["method"] for r in sym] == ["truncated", "dense"] and sym[0]["n_known"] == 539
    assert sym[0]["pairs_per_query"] < sym[1]["pairs_per_query"] == 539


def test_print_table_prints_rows_and_summary(capsys):
    rows = bench.run_core_benchmark(n_query=20, n_known=(100,), repeats=1, layouts=("object",),
                                    methods=("truncated",), max_neighbors=(), symmetric_known=())
    assert [r["method"] for r in rows] == ["truncated"]
    bench.print_table(rows)
    out = capsys.readouterr().out
    assert "| object | 100 | truncated |" in out and "object, truncated:" in out


def test_main_prints_a_table(capsys, tmp_path):
    path = tmp_path / "rows.json"
    assert bench.main(["--n-query", "20", "--n-known", "100", "--repeats", "1", "--no-dense",
                       "--symmetric-known", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "median (ms)" in out and "truncated" in out and "capped K=64" in out
    rows = json.loads(path.read_text())["rows"]
    assert {r["method"] for r in rows} == {"truncated", "capped K=64"}
