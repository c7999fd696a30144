"""Fixtures shared by the test packages (tests/net, tests/detect, ...)."""

import pytest


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp("tiny") / "ds"
    cfg = SynthConfig(scenes=3, views=2, width=160, height=128, parts=(5, 7), seed=3, material="matte")
    generate_dataset(builtin_part("zigzag"), out, cfg, workers=1, progress=False)
    return out
