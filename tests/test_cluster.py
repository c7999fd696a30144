"""Scale-out on Ray (``activepose[cluster]``): ``synth`` and ``evaluate --ray`` give a serial run's output, on one local
cluster of two workers that every test here shares."""

import json
import socket
import subprocess
import sys
import time

import pytest

ray = pytest.importorskip("ray")

from activepose.cli import main  # noqa: E402
from activepose.errors import InputError  # noqa: E402

SYNTH = ["--scenes", "3", "--views", "4", "--width", "160", "--height", "120", "--parts", "4-6", "--seed", "3",
         "--material", "matte", "--quiet"]
EVALUATE = ["--measurements", "simulated", "--view-counts", "2,3", "--policies", "random,nbv-occlusion",
            "--max-views", "4"]


@pytest.fixture(scope="module")
def cluster():
    """The address of a local Ray cluster of two worker CPUs, this process its first driver."""
    import logging

    if ray.is_initialized():
        ray.shutdown()
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The dataset of ``synth --workers 1``."""
    out = tmp_path_factory.mktemp("cluster") / "serial"
    assert main(["synth", "--out", str(out), *SYNTH, "--workers", "1"]) == 0
    return out


def _files(root):
    """Every file's bytes; ``dataset_info.json`` without its summary (timings, workers)."""
    got = {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    info = json.loads(got.pop("dataset_info.json"))
    summary = info.pop("summary")
    return got, info, summary


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cli(*args, timeout=120):
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "activepose.cli", *args], capture_output=True, text=True,
                       timeout=timeout)
    return r, time.monotonic() - t0


def test_synth_on_ray_writes_the_files_of_one_worker(cluster, serial, tmp_path):
    # Another process joins the cluster by its address, as on a real cluster's head node.
    out = tmp_path / "ray"
    r, _ = _cli("synth", "--out", str(out), *SYNTH, "--ray", cluster)
    assert r.returncode == 0, r.stderr
    files, info, summary = _files(out)
    want, want_info, want_summary = _files(serial)
    assert files.keys() == want.keys() and len(files) > 50
    assert [k for k in files if files[k] != want[k]] == []  # byte for byte: images, masks, annotations
    assert info == want_info
    assert summary["ray"] == cluster and summary["workers"] == 2 and want_summary["workers"] == 1
    assert {k: summary[k] for k in ("scenes", "views", "parts_total")} == \
        {k: want_summary[k] for k in ("scenes", "views", "parts_total")}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ray"]  # built in a hidden sibling, renamed into place


def _report(out):
    """The report without its timings: records.csv less its seconds, the tables, report.md less time per view."""
    got = {f: (out / f).read_text() for f in ("accuracy.csv", "policies.csv")}
    got["records"] = [line.rsplit(",", 1)[0] for line in (out / "records.csv").read_text().splitlines()]
    got["report"] = (out / "report.md").read_text().split("## Time per view")[0]
    return got


def test_evaluate_on_ray_reports_the_numbers_of_a_serial_run(cluster, serial, tmp_path):
    assert main(["evaluate", "--dataset", str(serial), "--out", str(tmp_path / "a"), *EVALUATE]) == 0
    assert main(["evaluate", "--dataset", str(serial), "--out", str(tmp_path / "b"), *EVALUATE,
                 "--ray", cluster]) == 0
    a, b = _report(tmp_path / "a"), _report(tmp_path / "b")
    assert len(a["records"]) == 1 + 3 * 4  # header + 3 bins × (2 fixed counts + 2 policies)
    assert a == b
    assert not (tmp_path / "b" / ".resume").exists()


@pytest.mark.parametrize("cmd", [["synth", "--out", "o"], ["evaluate", "--dataset", "d", "--out", "o"]])
def test_an_address_where_no_cluster_answers_fails_at_once_naming_it(cmd, tmp_path):
    address = f"127.0.0.1:{_free_port()}"
    r, took = _cli(*[str(tmp_path / a) if a in ("o", "d") else a for a in cmd], "--ray", address)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and address in err[0] and "Traceback" not in r.stderr, r.stderr
    assert took < 30
    assert not (tmp_path / "o").exists()


def test_workers_and_ray_are_one_or_the_other(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "o"), "--workers", "2", "--ray", "auto"]) == 2
    assert "--workers and --ray: choose one" in capsys.readouterr().err


def test_a_port_that_takes_the_connection_and_never_answers_is_refused_within_30_s(tmp_path):
    with socket.socket() as s:  # accepts (the kernel's backlog) and says nothing: ray.init alone waits minutes
        s.bind(("127.0.0.1", 0))
        s.listen(4)
        address = f"127.0.0.1:{s.getsockname()[1]}"
        r, took = _cli("synth", "--out", str(tmp_path / "o"), "--ray", address, timeout=60)
    assert r.returncode == 2 and address in r.stderr and "no answer" in r.stderr, r.stderr
    assert took < 30


def test_ray_map_keeps_the_order_and_a_tasks_input_error(cluster):
    import math

    from activepose.cluster import _parse, connect, ray_map

    assert ray_map(math.factorial, [5, 3, 0, 4], cluster) == [120, 6, 1, 24]
    assert ray_map(math.factorial, [3, 2], cluster, on_result=lambda i, v: (i, v)) == [(0, 6), (1, 2)]
    with pytest.raises(InputError, match="nonsense: expected auto or HOST:PORT"):
        ray_map(_parse, ["nonsense"], cluster, args=("x",))  # raised in the worker, as it was
    with pytest.raises(InputError, match="asks for 1 GPUs and the Ray cluster has 0"):
        ray_map(math.factorial, [1], cluster, num_gpus=1)  # rather than wait for a GPU forever
    with pytest.raises(InputError, match="connected to the Ray cluster at .* already"):
        connect(f"10.0.0.1:{_free_port()}")


def test_without_ray_the_error_says_what_to_install(monkeypatch):
    from activepose.cluster import connect

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(InputError, match=r"activepose\[cluster\]"):
        connect("auto")
