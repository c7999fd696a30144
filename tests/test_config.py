"""Config files: frozen dataclasses filled from TOML tables; errors name the key and the file."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from typing import Literal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.config import ConfigError, from_dict, load_config, to_dict


@dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    """A number."""
    steps: int = 3
    """An integer, >= 1."""
    offsets: tuple[float, ...] = ()
    """Any number of numbers."""

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"Inner: steps must be >= 1, got {self.steps}")


@dataclass(frozen=True)
class Outer:
    name: str = "a"
    on: bool = True
    limit: float | None = 2.0
    box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    mode: Literal["fast", "slow"] = "fast"
    inner: Inner = field(default_factory=Inner)
    maybe: Inner | None = None


def _toml(text: str) -> dict:
    return tomllib.loads(text)


def test_nested_tables_override_only_what_they_state():
    got = from_dict(Outer, _toml("name = 'b'\n[inner]\ngain = 3\noffsets = [0.1, 0.2]\n"))
    assert got == Outer(name="b", inner=Inner(gain=3.0, offsets=(0.1, 0.2)))
    assert isinstance(got.inner.gain, float)  # TOML's 3 is an int; the field is a float
    base = Outer(inner=Inner(steps=7))
    assert from_dict(Outer, {"inner": {"gain": 2.0}}, base=base).inner == Inner(gain=2.0, steps=7)


def test_none_sets_an_optional_field_and_a_table_fills_an_optional_dataclass():
    got = from_dict(Outer, {"limit": "none", "box": "None", "maybe": {"steps": 2}})
    assert got.limit is None and got.box is None and got.maybe == Inner(steps=2)
    with pytest.raises(ConfigError, match="'name' must be a string"):
        from_dict(Outer, {"name": 5})
    assert from_dict(Outer, {"name": "none"}).name == "none"  # not optional: the string itself


def test_an_unknown_key_names_the_dotted_key_the_source_and_the_keys_there_are():
    with pytest.raises(ConfigError) as e:
        from_dict(Outer, {"inner": {"gian": 1.0}}, source="my.toml")
    msg = str(e.value)
    assert msg.startswith("my.toml: ") and "'inner.gian'" in msg and "gain, offsets, steps" in msg


@pytest.mark.parametrize("data,key,what", [
    ({"on": 1}, "'on'", "true or false"),
    ({"inner": {"steps": 2.5}}, "'inner.steps'", "an integer"),
    ({"inner": {"steps": True}}, "'inner.steps'", "an integer"),
    ({"inner": {"gain": "big"}}, "'inner.gain'", "a number"),
    ({"inner": {"gain": math.inf}}, "'inner.gain'", "finite"),
    ({"inner": 3}, "'inner'", "must be a table"),
    ({"mode": "medium"}, "'mode'", "one of 'fast', 'slow'"),
    ({"inner": {"offsets": [0.1, "x"]}}, "'inner.offsets[1]'", "a number"),
    ({"inner": {"offsets": 0.1}}, "'inner.offsets'", "must be a list"),
])
def test_a_wrong_type_names_the_key_and_what_it_must_be(data, key, what):
    with pytest.raises(ConfigError) as e:
        from_dict(Outer, data, source="f.toml")
    assert str(e.value).startswith("f.toml: ") and key in str(e.value) and what in str(e.value)


def test_tuple_lengths_are_checked():
    assert from_dict(Outer, {"box": [[0, 0, 0], [2, 2, 2]]}).box == ((0.0, 0.0, 0.0), (2.0, 2.0, 2.0))
    with pytest.raises(ConfigError, match=r"'box\[1\]' must have 3 entries, got 2"):
        from_dict(Outer, {"box": [[0, 0, 0], [2, 2]]})
    with pytest.raises(ConfigError, match="'box' must have 2 entries, got 1"):
        from_dict(Outer, {"box": [[0, 0, 0]]})


def test_a_post_init_error_names_the_source():
    with pytest.raises(ConfigError, match="^f.toml: Inner: steps must be >= 1, got 0$"):
        from_dict(Outer, {"inner": {"steps": 0}}, source="f.toml")


def test_load_config_reads_a_file_and_names_it_in_every_error(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("limit = 'none'\n[inner]\nsteps = 5\n")
    assert load_config(Outer, p) == Outer(limit=None, inner=Inner(steps=5))
    p.write_text("limit = \n")
    with pytest.raises(ConfigError, match=f"^{p}: not valid TOML"):
        load_config(Outer, p)
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(Outer, tmp_path / "missing.toml")
    p.write_text("[inner]\nstep = 5\n")
    with pytest.raises(ConfigError, match=f"^{p}: unknown key 'inner.step'"):
        load_config(Outer, p)


def test_the_product_configs_load_from_toml_and_round_trip():
    from activepose.match import TemplateConfig
    from activepose.pipeline import PipelineConfig
    from activepose.synth import SynthConfig

    for cls in (PipelineConfig, SynthConfig, TemplateConfig):
        assert from_dict(cls, to_dict(cls())) == cls()
    got = from_dict(PipelineConfig, _toml("threads = 1\n[frontend]\nscreen_sigmas = 'none'\n"
                                          "[scene.rescue]\nfit_ratio = 0.8\n[information]\nresolution_px = 90\n"))
    assert got.threads == 1 and got.frontend.screen_sigmas is None and got.scene.rescue.fit_ratio == 0.8
    assert got.information.resolution_px == 90.0 and got.scene.probe == PipelineConfig().scene.probe


_finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=80, deadline=None)
@given(name=st.text(max_size=8), on=st.booleans(), limit=st.none() | _finite,
       box=st.none() | st.tuples(st.tuples(_finite, _finite, _finite), st.tuples(_finite, _finite, _finite)),
       mode=st.sampled_from(["fast", "slow"]), gain=_finite, steps=st.integers(1, 10 ** 6),
       offsets=st.lists(_finite, max_size=4).map(tuple),
       maybe=st.none() | st.integers(1, 9).map(lambda k: Inner(steps=k)))
def test_to_dict_round_trips_through_from_dict(name, on, limit, box, mode, gain, steps, offsets, maybe):
    cfg = Outer(name, on, limit, box, mode, Inner(gain, steps, offsets), maybe)
    assert from_dict(Outer, to_dict(cfg)) == cfg
