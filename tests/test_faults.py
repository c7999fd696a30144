"""Generated bad input (``benchmarks/bench_faults.py``, fewer cases, drawn by hypothesis): damaged datasets,
meshes, weights and settings files, bad command lines and bad live-API calls each end in an error naming the file
or argument, a warning, or the undamaged input's result; never a traceback or a silently different result."""

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_faults.py"


@pytest.fixture(scope="module")
def faults():
    spec = importlib.util.spec_from_file_location("bench_faults", BENCH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_faults"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def targets(faults, tmp_path_factory):
    return faults.build_targets(tmp_path_factory.mktemp("faults"), ("dataset", "mesh", "weights", "config", "cli"))


def _check(faults, target, seed: int):
    case = target.cases(1, np.random.default_rng(seed))[0]
    r = target.run(case)
    assert r.outcome in ("error", "warning", "correct"), (r.case, r.outcome, r.detail)
    return r


SEEDS = st.integers(0, 2**31 - 1)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
SLOW = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FAST
@given(seed=SEEDS)
def test_a_damaged_dataset_is_refused_naming_the_file_or_read_as_before(faults, targets, seed):
    _check(faults, targets["dataset"], seed)


@FAST
@given(seed=SEEDS)
def test_a_damaged_settings_file_is_refused_naming_file_and_key(faults, targets, seed):
    _check(faults, targets["config"], seed)


@SLOW
@given(seed=SEEDS)
def test_a_damaged_mesh_is_refused_or_warned_about(faults, targets, seed):
    _check(faults, targets["mesh"], seed)


@SLOW
@given(seed=SEEDS)
def test_damaged_weights_are_refused_naming_the_file(faults, targets, seed):
    r = _check(faults, targets["weights"], seed)
    assert r.outcome == "error"  # a weights file is never partly right


@SLOW
@given(seed=SEEDS)
def test_a_bad_argument_ends_with_exit_2_and_one_line_naming_it(faults, targets, seed):
    r = _check(faults, targets["cli"], seed)
    assert r.outcome == "error"


def test_the_outcomes_are_told_apart(faults, targets, tmp_path):
    """The classifier itself: a NaN that got through is ``wrong``, an unnamed error ``unnamed``, a bug
    ``traceback`` (else the suite could not fail)."""
    from activepose.errors import InputError

    case = faults.Case("dataset", "x", "nan", 0)
    assert faults.classify(case, lambda: np.array([np.nan]), np.array([1.0]), ("x",)).outcome == "wrong"
    assert faults.classify(case, lambda: np.array([1.0]), np.array([1.0]), ("x",)).outcome == "correct"

    def unnamed():
        raise InputError("bad value")

    def bug():
        raise IndexError("oops")

    assert faults.classify(case, unnamed, None, ("scene_gt.json",)).outcome == "unnamed"
    assert faults.classify(case, bug, None, ("x",)).outcome == "traceback"


@pytest.mark.slow
def test_bad_live_api_calls_are_refused_and_leave_the_state_alone(faults, tmp_path):
    live = faults.build_targets(tmp_path, ("live",))["live"]
    rng = np.random.default_rng(5)
    results = [live.run(c) for c in live.cases(40, rng)]
    bad = [(r.case.damage, r.outcome, r.detail) for r in results if r.outcome not in ("error", "warning")]
    assert not bad, bad
