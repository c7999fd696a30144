"""Result tables (markdown, CSV) and curves (PNG) in the paper's layouts."""

import csv
import sys

import numpy as np
import pytest
from PIL import Image

from activepose.evaluate.report import (
    accuracy_table,
    plot_curves,
    plot_entropy_accuracy,
    policy_table,
    write_csv,
    write_markdown,
)

ROWS = [
    {"part": "zigzag", "views": 4, "add": 0.9734, "strict": 0.88, "n": 312},
    {"part": "zigzag", "views": 8, "add": 0.991, "strict": 0.9349, "n": 312},
    {"part": "gear", "views": 8, "add": 0.95, "strict": 0.90, "n": 200},
    {"part": "gear", "views": 4, "add": 0.90, "strict": 0.80, "n": 200},
]


def _table(md):
    """Markdown table → list of rows of stripped cells (alignment row dropped)."""
    lines = [ln for ln in md.strip().splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    assert set("".join(cells[1])) <= set(":- ")
    return [cells[0]] + cells[2:]


def test_accuracy_table_layout_and_numbers():
    t = _table(accuracy_table(ROWS))
    assert t[0] == ["Part", "ADD* (4 views)", "5mm/10° (4 views)", "ADD* (8 views)", "5mm/10° (8 views)"]
    assert t[1] == ["zigzag", "97.3", "88.0", "99.1", "93.5"]
    assert t[2] == ["gear", "90.0", "80.0", "95.0", "90.0"]
    assert t[3][0] == "**Mean**"
    assert t[3][1:] == [f"{(97.34 + 90.0) / 2:.1f}", "84.0", f"{(99.1 + 95.0) / 2:.1f}", f"{(93.49 + 90) / 2:.1f}"]
    assert len(t) == 4


def test_accuracy_table_single_part_has_no_mean_row():
    md = accuracy_table([r for r in ROWS if r["part"] == "zigzag"])
    assert "Mean" not in md
    assert len(_table(md)) == 2


def test_accuracy_table_marks_missing_cells_and_skips_their_mean():
    t = _table(accuracy_table(ROWS[:3]))  # gear lacks 4 views
    assert t[2] == ["gear", "–", "–", "95.0", "90.0"]
    assert t[3] == ["**Mean**", "–", "–", "97.0", f"{(93.49 + 90) / 2:.1f}"]


def test_accuracy_table_one_view_is_singular():
    assert "ADD* (1 view)" in accuracy_table([{"part": "p", "views": 1, "add": 0.5, "strict": 0.25}])


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ([], "rows is empty"),
        ([{"part": "p", "add": 0.5, "strict": 0.5}], "no 'views' key"),
        ([{"views": 4, "add": 0.5, "strict": 0.5}], "no 'part' key"),
        ([{"part": "p", "views": 4, "add": 97.3, "strict": 0.5}], "not a fraction"),
        ([{"part": "p", "views": 4.5, "add": 0.5, "strict": 0.5}], "positive integer"),
        ([{"part": "p", "views": 4, "add": "x", "strict": 0.5}], "must be a number"),
        ([ROWS[0], dict(ROWS[0])], "repeats part 'zigzag'"),
    ],
)
def test_accuracy_table_rejects_bad_rows(rows, match):
    with pytest.raises(ValueError, match=match):
        accuracy_table(rows)


def test_policy_table_layout():
    rows = [
        {"part": "zigzag", "policy": "ours", "add": 0.962, "strict": 0.851},
        {"part": "zigzag", "policy": "random", "add": 0.90, "strict": 0.7},
        {"part": "gear", "policy": "ours", "add": 0.5, "strict": 0.25},
        {"part": "gear", "policy": "random", "add": 0.4, "strict": 0.2},
    ]
    t = _table(policy_table(rows))
    assert t[0] == ["Part", "ADD* (ours)", "5mm/10° (ours)", "ADD* (random)", "5mm/10° (random)"]
    assert t[1] == ["zigzag", "96.2", "85.1", "90.0", "70.0"]
    assert t[2] == ["gear", "50.0", "25.0", "40.0", "20.0"]
    assert t[3] == ["**Mean**", "73.1", "55.0", "65.0", "45.0"]
    assert "Mean" not in policy_table(rows[:2])
    with pytest.raises(ValueError, match="rows is empty"):
        policy_table([])
    with pytest.raises(ValueError, match="no 'policy' key"):
        policy_table([{"part": "p", "add": 0.1, "strict": 0.1}])


def test_csv_round_trips(tmp_path):
    cols = ["part", "views", "add", "strict", "n"]
    path = write_csv(tmp_path / "out" / "acc.csv", ROWS + [{"part": "x", "views": 2}], cols)
    with open(path, newline="") as f:
        back = list(csv.DictReader(f))
    assert [list(r) for r in back] == [cols] * 5
    for r, b in zip(ROWS, back, strict=False):
        assert b["part"] == r["part"] and int(b["views"]) == r["views"] and int(b["n"]) == r["n"]
        assert float(b["add"]) == r["add"] and float(b["strict"]) == r["strict"]
    assert back[-1]["add"] == "" and back[-1]["part"] == "x"
    assert sorted(p.name for p in path.parent.iterdir()) == ["acc.csv"]  # no temporary file left


def test_csv_default_columns_and_errors(tmp_path):
    path = write_csv(tmp_path / "a.csv", [{"a": 1}, {"b": 2, "a": 3}])
    with open(path, newline="") as f:
        assert list(csv.DictReader(f)) == [{"a": "1", "b": ""}, {"a": "3", "b": "2"}]
    with pytest.raises(ValueError, match="no rows and no columns"):
        write_csv(tmp_path / "b.csv", [])
    with pytest.raises(ValueError, match="unique"):
        write_csv(tmp_path / "c.csv", [{"a": 1}], ["a", "a"])
    header_only = write_csv(tmp_path / "d.csv", [], ["part", "add"])
    assert header_only.read_text() == "part,add\n"


def test_write_markdown(tmp_path):
    path = write_markdown(tmp_path / "r" / "t.md", accuracy_table(ROWS))
    assert path.read_text(encoding="utf-8").startswith("| Part |")
    assert write_markdown(tmp_path / "u.md", "# x").read_text() == "# x\n"


def _check_png(path):
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert im.width > 100 and im.height > 100
        arr = np.asarray(im.convert("RGB"))
    assert len(np.unique(arr.reshape(-1, 3), axis=0)) > 10  # not a blank canvas
    return arr


def test_plot_curves_writes_png(tmp_path):
    rng = np.random.default_rng(0)
    n = np.arange(1, 9)
    curves = {
        "active": (n, np.clip(0.5 + 0.06 * n + rng.normal(0, 0.02, (5, 8)), 0, 1)),
        "random": (n, 0.4 + 0.05 * n),
    }
    path = plot_curves(curves, tmp_path / "fig" / "curves.png", title="zigzag")
    _check_png(path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["curves.png"]


def test_plot_curves_rejects_bad_curves(tmp_path):
    n = np.arange(1, 5)
    with pytest.raises(ValueError, match=r"curve 'a'.*\(4,\).*\(3,\)"):
        plot_curves({"a": (n, np.zeros(3))}, tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"curve 'b'.*\(2, 5\)"):
        plot_curves({"b": (n, np.zeros((2, 5)))}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="at least one curve"):
        plot_curves({}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="pair"):
        plot_curves({"c": n}, tmp_path / "x.png")
    assert not list(tmp_path.iterdir())


def test_plot_entropy_accuracy_writes_png(tmp_path):
    n = np.arange(1, 7)
    h = 30.0 * np.exp(-0.5 * n)
    path = plot_entropy_accuracy(n, h, 0.3 + 0.1 * n, np.stack([0.5 + 0.08 * n, 0.45 + 0.08 * n]),
                                 tmp_path / "demo.png", title="demo")
    arr = _check_png(path)
    assert arr.shape[1] > arr.shape[0]  # two panels side by side
    with pytest.raises(ValueError, match=r"strict.*\(6,\)"):
        plot_entropy_accuracy(n, h, np.zeros(5), np.zeros(6), tmp_path / "bad.png")


def test_plots_leave_pyplot_alone(tmp_path):
    had_pyplot = "matplotlib.pyplot" in sys.modules
    plot_curves({"a": ([1, 2, 3], [0.1, 0.2, 0.3])}, tmp_path / "p.png")
    if had_pyplot:
        assert not sys.modules["matplotlib.pyplot"].get_fignums()
    else:
        assert "matplotlib.pyplot" not in sys.modules
