"""A few real training steps reduce the loss; checkpoints resume; packed weights round-trip."""

import pytest
import torch

from activepose.net.checkpoint import (
    build_network,
    export_weights,
    load_file,
    pack_state,
    unpack_state,
)
from activepose.net.data import AugmentConfig, CropSetConfig, build_crop_set
from activepose.net.mecnet import MECNet, MECNetConfig, mecnet_loss
from activepose.net.resnet import ResNetConfig
from activepose.net.train import TrainConfig, _crop_sampler, calibrate_checkpoint, calibrate_cov, fit, train_mecnet

TINY = MECNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), decoder_width=8, crop=64)
QUIET = dict(progress=False, threads=1, warmup_steps=2)


@pytest.fixture(scope="module")
def crops(tiny_dataset):
    return build_crop_set(tiny_dataset, CropSetConfig(crop=64), progress=False)


def test_a_few_steps_reduce_the_loss(crops, tmp_path):
    torch.manual_seed(0)
    model = MECNet(TINY)
    sample = _crop_sampler(crops, 16, AugmentConfig(occlude_prob=0, shape_prob=0, color=0, noise=0), 64)
    fixed = sample(torch.Generator().manual_seed(0))  # one batch, learnt by heart: loss must drop

    def loss_fn(out, t):
        return mecnet_loss(out, *t)

    with torch.no_grad():
        before = float(loss_fn(model.eval()(fixed[0]), fixed[1])[0])
    prog = fit(model, lambda g: fixed, loss_fn, TrainConfig(max_steps=25, lr=3e-3, **QUIET), tmp_path / "m.pt",
               {"kind": "mecnet", "part": "zigzag", "arch": {}})
    with torch.no_grad():
        after = float(loss_fn(model.eval()(fixed[0]), fixed[1])[0])
    assert prog["steps"] == 25 and after < 0.8 * before
    assert 0 < calibrate_cov(model, crops) < float("inf")


def test_train_resume_and_export(tiny_dataset, tmp_path):
    from activepose.detect.centernet import CenterNetConfig
    from activepose.detect.train import train_detector

    ck = tmp_path / "mec.pt"
    cfg = TrainConfig(max_steps=3, batch=4, **QUIET)
    p = train_mecnet(tiny_dataset, ck, cfg, TINY, CropSetConfig(crop=64))
    assert p["steps"] == 3 and "held_out" in p
    p2 = train_mecnet(tiny_dataset, ck, TrainConfig(max_steps=5, batch=4, **QUIET), TINY, CropSetConfig(crop=64),
                      resume=True)
    assert p2["steps"] == 5
    assert calibrate_checkpoint(tiny_dataset, ck, progress=False) > 0
    other = MECNetConfig(encoder=ResNetConfig(width=16, layers=(1, 1, 1, 1)), decoder_width=8, crop=64)
    with pytest.raises(ValueError, match="arch"):
        train_mecnet(tiny_dataset, ck, cfg, other, CropSetConfig(crop=64), resume=True)
    with pytest.raises(ValueError, match="part"):
        train_mecnet(tiny_dataset, ck, cfg, TINY, CropSetConfig(crop=64), part="gear")

    det_cfg = CenterNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), head_width=8, image_size=(160, 128))
    train_detector(tiny_dataset, tmp_path / "det.pt", TrainConfig(max_steps=2, batch=2, **QUIET), det_cfg)
    w = export_weights(tmp_path / "det.pt", ck, tmp_path / "zigzag.pt")
    assert w["part"] == "zigzag" and load_file(tmp_path / "zigzag.pt")["kind"] == "weights"
    with pytest.raises(ValueError, match="detector checkpoint"):
        export_weights(ck, ck, tmp_path / "x.pt")


def test_packed_state_round_trip_and_architecture_mismatch():
    net = MECNet(TINY)
    sd = net.state_dict()
    back = unpack_state(pack_state(sd, min_numel=64))
    assert set(back) == set(sd)
    for k, v in sd.items():
        if v.is_floating_point():
            assert (back[k] - v).abs().max() <= 0.01 * v.abs().max() + 1e-3
    from dataclasses import asdict

    arch = asdict(TINY)
    assert isinstance(build_network("mecnet", arch, pack_state(sd)), MECNet)
    arch["decoder_width"] = 16
    with pytest.raises(ValueError, match="do not fit"):
        build_network("mecnet", arch, sd)


def test_foreign_files_are_refused(tmp_path):
    p = tmp_path / "junk.pt"
    p.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a readable"):
        load_file(p)
    torch.save({"a": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an activepose"):
        load_file(tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError):
        load_file(tmp_path / "missing.pt")
