"""The core benchmark runs and reports what it promises (tiny sizes)."""

from drake_grasp.core import bench


def test_run_core_benchmark_rows():
    rows = bench.run_core_benchmark(n_query=50, n_known=(200, 2000), repeats=1, seed=0)
    assert len(rows) == 2 * 2 * 2  # layouts x sizes x methods
    for r in rows:
        assert {"n_query", "n_known", "method", "median_s", "layout"} <= set(r)
        assert r["median_s"] > 0 and r["n_query"] == 50
    trunc = [r for r in rows if r["method"] == "truncated"]
    assert all(r["max_abs_diff"] < 1e-3 and r["pairs_per_query"] > 0 for r in trunc)
    assert "| object |" in bench.format_table(rows)


def test_main_prints_a_table(capsys):
    assert bench.main(["--n-query", "20", "--n-known", "100", "--repeats", "1", "--no-dense"]) == 0
    out = capsys.readouterr().out
    assert "median (ms)" in out and "truncated" in out
