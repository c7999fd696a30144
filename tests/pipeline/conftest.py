"""A small 640×480 bin of the default part (the shipped detector's input size), rendered once."""

import pytest


@pytest.fixture(scope="session")
def bin_dataset(tmp_path_factory):
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp("pipeline") / "ds"
    cfg = SynthConfig(scenes=1, views=6, parts=(10, 10), seed=11, material="matte")
    generate_dataset(builtin_part("zigzag"), out, cfg, workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def frontend():
    from activepose.match import TemplateBank
    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.pipeline import LearnedFrontEnd, PipelineConfig

    cfg = PipelineConfig()
    return LearnedFrontEnd(FramePredictor.load(threshold=cfg.detector_threshold),
                           TemplateBank.cached(builtin_part("zigzag")), cfg.frontend)
