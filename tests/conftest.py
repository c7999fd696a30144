"""Fixtures shared by the test packages (tests/net, tests/detect, ...)."""

import pytest


def _tiny(tmp_path_factory, part: str, scenes: int, parts: tuple[int, int], seed: int):
    """A 160×128 matte dataset of ``scenes`` bins × 2 views of a built-in part."""
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp(f"tiny_{part}") / "ds"
    cfg = SynthConfig(scenes=scenes, views=2, width=160, height=128, parts=parts, seed=seed, material="matte")
    generate_dataset(builtin_part(part), out, cfg, workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    return _tiny(tmp_path_factory, "zigzag", 3, (5, 7), 3)


@pytest.fixture(scope="session")
def tiny_gear_dataset(tmp_path_factory):
    return _tiny(tmp_path_factory, "gear", 2, (4, 6), 4)


@pytest.fixture(scope="session")
def zigzag_only_weights(tmp_path_factory):
    """The shipped networks in a weights file for one part (``zigzag``): what ``activepose train --export``
    writes for a dataset of one part, and what must refuse any other part."""
    from activepose.net.checkpoint import default_weights
    from activepose.nn.checkpoint import atomic_save, load_file

    w = load_file(default_weights("zigzag"))
    w["part"], w["parts"] = "zigzag", ["zigzag"]
    path = tmp_path_factory.mktemp("weights") / "zigzag.pt"
    atomic_save(w, path, compress=True)
    return path
