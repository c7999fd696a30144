"""Atomic writes: all or nothing, and files as readable as a plain ``open()`` would make them."""

import os
import stat

import numpy as np
import pytest

from activepose.data.bop import atomic_write_png
from activepose.io import atomic_path, atomic_write_json, new_file_mode


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    new_file_mode.cache_clear()
    yield
    os.umask(old)
    new_file_mode.cache_clear()


def _mode(p) -> int:
    return stat.S_IMODE(os.stat(p).st_mode)


def test_atomic_files_get_a_plain_files_mode(tmp_path, umask_022):
    from activepose.nn.checkpoint import atomic_save

    atomic_write_json(tmp_path / "a.json", {"x": 1})
    atomic_write_png(tmp_path / "b.png", np.zeros((4, 4), np.uint8))
    atomic_save({"x": 1}, tmp_path / "c.pt")
    (tmp_path / "plain").write_text("x")
    for name in ("a.json", "b.png", "c.pt"):
        assert _mode(tmp_path / name) == _mode(tmp_path / "plain") == 0o644, name


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "r.json"
    atomic_write_json(out, {"run": 1})
    with pytest.raises(RuntimeError), atomic_path(out) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert out.read_text() == atomic_write_json(tmp_path / "s.json", {"run": 1}).read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "s.json"]


def test_an_output_lock_stops_a_second_run_and_is_taken_over_from_a_dead_one(tmp_path):
    import subprocess
    import sys

    from activepose.io import output_lock

    out = tmp_path / "results.csv"
    with output_lock(out) as lock:
        assert lock.read_text() == str(os.getpid())
        other = subprocess.run([sys.executable, "-c", "from activepose.io import output_lock\n"
                                f"with output_lock({str(out)!r}):\n    pass\n"], capture_output=True, text=True)
        assert other.returncode != 0 and "another run" in other.stderr
    assert not lock.exists()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock.write_text(str(dead.pid))  # a killed run's lock
    with output_lock(out):
        assert lock.read_text() == str(os.getpid())


def test_a_killed_writers_temporary_file_is_removed_by_the_next_write(tmp_path):
    """kill -9 between write and rename leaves ``.NAME.PID.*.tmp``; the next atomic write of that file removes
    it when its process is gone, and leaves a live writer's alone."""
    import os
    import subprocess
    import sys

    from activepose.io import atomic_write_text

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    stale = tmp_path / f".out.json.{int(dead.stdout)}.abc123.tmp"
    live = tmp_path / f".out.json.{os.getpid()}.def456.tmp"
    other = tmp_path / f".other.json.{int(dead.stdout)}.abc123.tmp"
    for p in (stale, live, other):
        p.write_text("half")
    atomic_write_text(tmp_path / "out.json", "{}")
    assert (tmp_path / "out.json").read_text() == "{}"
    assert not stale.exists() and live.exists() and other.exists()
