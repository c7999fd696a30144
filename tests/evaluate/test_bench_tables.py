"""The tables `benchmarks/bench_parts.py` writes from its rows' per-bin records: seeds pooled, weights against
weights. Rows are made here, with known per-bin counts."""

import importlib.util
import re
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_parts.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_parts_under_test", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(weights: str, seed: int, ok_4: list[int], trials: int = 20, part: str = "fandisk") -> dict:
    """A row of fixed-view records only: bin k has ``ok_4[k]`` of ``trials`` right at 4 views (and at 8)."""
    recs = [{"scene": f"{k:06d}", "mode": "fixed", "n_views": [4, 8], "add": [s / trials, s / trials],
             "strict": [s / trials, s / trials], "trials": [trials, trials]} for k, s in enumerate(ok_4)]
    return {"part": part, "weights": f"{weights} +probe", "seed": seed, "scenes": len(ok_4), "records": recs}


def test_rows_of_several_seeds_pool_into_one_benchmark_whose_bins_stay_apart(bench):
    a = _row("w.pt", 901, [20] * 8)
    b = _row("w.pt", 555, [10] * 8)
    pooled = bench.pooled_records([a, b])
    assert len({x.scene for x in pooled}) == 16  # the same scene names on two seeds are two bins
    table = bench.interval_table([a, b])
    line = next(x for x in table if "2 seeds pooled" in x)
    assert "| 16 (555, 901) |" in line
    assert "75.0 [" in line  # half the bins at 100 %, half at 50 %
    # a part measured on one seed has no pooled row
    assert not any("seeds pooled" in x for x in bench.interval_table([a]))


def test_later_weights_are_compared_with_the_first_on_the_bins_both_measured(bench):
    old = [_row("old.pt", 901, [14, 16, 12, 15, 18, 13, 17, 15]), _row("old.pt", 555, [10] * 8)]
    better = [_row("new.pt", 901, [17, 19, 15, 18, 20, 16, 19, 18]), _row("new.pt", 777, [20] * 8)]
    table = bench.weights_table(old + better)
    assert len(table) == 3  # head, rule, one comparison
    line = table[2]
    assert "new.pt − old.pt (+probe)" in line
    assert "| 8 (901) |" in line  # only seed 901 has both; 555 and 777 have one label each
    # 3 more of 20 right in six bins, 2 in two: +13.75 points, and more than +10 in every resample
    cell = line.split("|")[4]
    assert cell.strip().startswith("75.0 → 88.8, **+")
    low, high = (float(v) for v in re.search(r"\[([-+\d.]+), ([-+\d.]+)\]", cell).groups())
    assert 10.0 < low < 13.75 < high < 17.0
    assert bench.weights_table(old) == []


def test_a_worse_label_reads_negative_and_an_unsettled_one_is_not_bold(bench):
    old = [_row("a.pt", 901, [15, 16, 14, 15, 16, 14, 15, 16])]
    mixed = [_row("b.pt", 901, [16, 15, 15, 14, 17, 13, 15, 16])]
    line = bench.weights_table(old + mixed)[2]
    assert "**" not in line.split("|")[4]  # the 4-view ADD* cell: ± one trial per bin, not settled


def test_two_labels_on_several_parts_get_the_mean_of_their_differences(bench):
    rows = [_row("old.pt", 901, [10] * 8, part="fandisk"), _row("new.pt", 901, [14] * 8, part="fandisk"),
            _row("old.pt", 901, [16] * 8, part="gear"), _row("new.pt", 901, [16] * 8, part="gear")]
    table = bench.weights_table(rows)
    assert len(table) == 2 + 3  # head, rule, two parts, their mean
    line = table[-1]
    assert line.startswith("| mean of 2 parts | new.pt − old.pt (+probe) | 16 (901) |")
    # fandisk +20 points in every bin, gear +0: the mean +10, and no resample moves it (every bin alike)
    assert line.split("|")[4].strip() == "65.0 → 75.0, **+10.0 [+10.0, +10.0]**"
    # one part with both labels: no mean row
    assert not any("mean of" in x for x in bench.weights_table(rows[:2] + rows[2:3]))


def test_a_policy_is_compared_across_labels_with_its_seeded_draws_summed_per_bin(bench):
    def policy_row(weights, ok):  # two Random draws per bin, ok[k] of 10 right in each, at 2, 3 and 4 views
        recs = [{"scene": f"{k:06d}", "mode": f"random#{d}", "n_views": [2, 3, 4], "add": [0.0, 0.0, s / 10],
                 "strict": [0.0, 0.0, s / 10], "trials": [10, 10, 10]} for k, s in enumerate(ok) for d in (0, 1)]
        return {"part": "gear", "weights": weights, "seed": 901, "scenes": len(ok), "records": recs}

    rows = [policy_row("a.pt", [5] * 8), policy_row("b.pt", [7] * 8), _row("a.pt", 901, [10] * 8, part="gear")]
    table = bench.weights_table(rows, "random")
    assert len(table) == 3 and "| ADD* 4 v | 5/10 4 v |" in table[0]  # the 2 + 2 runs' last view only
    assert "| 8 (901) |" in table[2]
    assert table[2].split("|")[4].strip() == "50.0 → 70.0, **+20.0 [+20.0, +20.0]**"
    assert bench.weights_table(rows, "nbv-occlusion") == []  # no runs of it
    assert bench.weights_table(rows) == []  # fixed views: only a.pt has them
