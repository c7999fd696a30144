"""A few real training steps reduce the loss; checkpoints resume; packed weights round-trip."""

import pytest
import torch

from activepose.net.checkpoint import build_network, export_weights
from activepose.net.data import AugmentConfig, CropSetConfig, build_crop_set
from activepose.net.mecnet import MECNet, MECNetConfig, mecnet_loss
from activepose.net.train import _crop_sampler, _run_crops, calibrate_checkpoint, calibrate_cov, train_mecnet
from activepose.nn.checkpoint import load_file, pack_state, unpack_state
from activepose.nn.precision import bf16_is_native
from activepose.nn.resnet import ResNetConfig
from activepose.nn.train import TrainConfig, _to_device, fit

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
    assert (tmp_path / "zigzag.pt").read_bytes()[:2] == b"\x1f\x8b"  # shipped weights are gzipped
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
    (tmp_path / "cut.pt").write_bytes(b"\x1f\x8b\x08\x00" + b"\x00" * 20)  # a gzip header, then nothing
    with pytest.raises(ValueError, match="not a readable"):
        load_file(tmp_path / "cut.pt")


def test_datasets_of_several_parts_train_generic_weights(tiny_dataset, tiny_gear_dataset, tmp_path):
    from dataclasses import asdict

    from activepose.detect.centernet import CenterNetConfig
    from activepose.detect.train import train_detector
    from activepose.net.predictor import FramePredictor
    from activepose.nn.checkpoint import initial_state
    from activepose.nn.datasets import GENERIC_PART, dataset_part, training_part

    assert training_part(tiny_dataset) == ("zigzag", dataset_part(tiny_dataset)[1], ["zigzag"])
    assert training_part([tiny_dataset, tiny_gear_dataset])[::2] == (GENERIC_PART, ["gear", "zigzag"])
    with pytest.raises(ValueError, match="generic"):
        training_part([tiny_dataset, tiny_gear_dataset], part="gear")
    with pytest.raises(ValueError, match="dataset_info"):
        training_part([tiny_dataset, tmp_path])

    # A zigzag network to start from, then a generic one fine-tuned from it at a negligible rate:
    # the start must be the zigzag state, not a random one.
    det_cfg = CenterNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), head_width=8, image_size=(160, 128))
    cfg = TrainConfig(max_steps=1, batch=4, **QUIET)
    train_mecnet(tiny_dataset, tmp_path / "zm.pt", cfg, TINY, CropSetConfig(crop=64))
    train_detector(tiny_dataset, tmp_path / "zd.pt", cfg, det_cfg)
    export_weights(tmp_path / "zd.pt", tmp_path / "zm.pt", tmp_path / "zigzag.pt")
    start = initial_state(tmp_path / "zigzag.pt", "mecnet", asdict(TINY))
    slow = TrainConfig(max_steps=1, batch=4, lr=1e-12, **QUIET)
    both = [tiny_dataset, tiny_gear_dataset]
    p = train_mecnet(both, tmp_path / "gm.pt", slow, TINY, CropSetConfig(crop=64), init=tmp_path / "zigzag.pt")
    assert p["steps"] == 1
    ck = load_file(tmp_path / "gm.pt")
    assert ck["part"] == GENERIC_PART and ck["parts"] == ["gear", "zigzag"]
    assert ck["init"] == str(tmp_path / "zigzag.pt")
    convs = [k for k, v in start.items() if v.ndim >= 2]  # BatchNorm running statistics do move
    assert convs and all(torch.allclose(ck["state"][k], start[k], atol=1e-6) for k in convs)
    assert not torch.allclose(MECNet(TINY).state_dict()[convs[0]], start[convs[0]])
    train_detector(both, tmp_path / "gd.pt", cfg, det_cfg, init=tmp_path / "zd.pt")
    w = export_weights(tmp_path / "gd.pt", tmp_path / "gm.pt", tmp_path / "generic.pt")
    assert w["part"] == GENERIC_PART and w["parts"] == ["gear", "zigzag"]
    with pytest.raises(ValueError, match="different parts"):  # the zigzag detector never saw the gear
        export_weights(tmp_path / "zd.pt", tmp_path / "gm.pt", tmp_path / "x.pt")
    # A detector of several parts serves a MEC-Net trained on some of them: the file is MEC-Net's part's.
    w = export_weights(tmp_path / "gd.pt", tmp_path / "zm.pt", tmp_path / "zigzag2.pt")
    assert w["part"] == "zigzag" and w["parts"] == ["zigzag"]
    assert FramePredictor.load(tmp_path / "zigzag2.pt", part="zigzag").part == "zigzag"
    with pytest.raises(ValueError, match="not 'gear'"):
        FramePredictor.load(tmp_path / "zigzag2.pt", part="gear")

    # Generic weights load for any part; a part's own weights refuse another part.
    assert FramePredictor.load(tmp_path / "generic.pt", part="dsub").part == GENERIC_PART
    with pytest.raises(ValueError, match="not 'gear'"):
        FramePredictor.load(tmp_path / "zigzag.pt", part="gear")
    with pytest.raises(ValueError, match="architecture"):
        initial_state(tmp_path / "zigzag.pt", "mecnet", {**asdict(TINY), "decoder_width": 16})
    with pytest.raises(ValueError, match="not a detector"):
        initial_state(tmp_path / "zm.pt", "detector", asdict(det_cfg))



def test_a_deeper_detector_starts_as_the_one_it_grows_from(tiny_dataset, tmp_path):
    from dataclasses import asdict, replace

    from activepose.detect.centernet import CenterNet, CenterNetConfig
    from activepose.detect.train import train_detector
    from activepose.nn.checkpoint import initial_state

    small = CenterNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), head_width=8, image_size=(160, 128))
    train_detector(tiny_dataset, tmp_path / "d.pt", TrainConfig(max_steps=2, batch=4, **QUIET), small)
    ck = load_file(tmp_path / "d.pt")
    net = CenterNet(small)
    net.load_state_dict(ck["state"])
    deep_cfg = replace(small, encoder=ResNetConfig(width=8, layers=(2, 1, 3, 2)))
    torch.manual_seed(1)
    deep = CenterNet(deep_cfg)
    deep.load_state_dict(initial_state(tmp_path / "d.pt", "detector", asdict(deep_cfg), fresh=deep.state_dict()))
    x = torch.rand(2, 3, 128, 160)
    with torch.no_grad():
        for a, b in zip(net.eval()(x), deep.eval()(x), strict=True):
            assert torch.equal(a, b)  # the added blocks are the identity: the same network to the bit
    # ... until it trains: the added blocks are parameters like any other (their last BN scale starts at 0)
    assert deep.encoder.stages[2][2].bn2.weight.requires_grad
    assert sum(p.numel() for p in deep.parameters()) > sum(p.numel() for p in net.parameters())
    train_detector(tiny_dataset, tmp_path / "deep.pt", TrainConfig(max_steps=1, batch=4, **QUIET), deep_cfg,
                   init=tmp_path / "d.pt")
    assert tuple(load_file(tmp_path / "deep.pt")["arch"]["encoder"]["layers"]) == (2, 1, 3, 2)
    # another width or another head: not a deepening; fewer blocks neither
    for bad in (replace(small, encoder=ResNetConfig(width=16, layers=(2, 1, 1, 1))), replace(small, head_width=16)):
        with pytest.raises(ValueError, match="only a deeper encoder"):
            initial_state(tmp_path / "d.pt", "detector", asdict(bad), fresh=CenterNet(bad).state_dict())
    deep_ck = tmp_path / "deep.pt"
    with pytest.raises(ValueError, match="differs"):
        initial_state(deep_ck, "detector", asdict(small), fresh=net.state_dict())
    with pytest.raises(ValueError, match="differs"):  # without the new network's state, no deepening
        initial_state(tmp_path / "d.pt", "detector", asdict(deep_cfg))

def test_calibration_of_several_parts_goes_in_chunks_and_export_needs_it(tiny_dataset, tiny_gear_dataset, crops,
                                                                           tmp_path):
    from activepose.detect.centernet import CenterNetConfig
    from activepose.detect.train import train_detector
    from activepose.net.train import evaluate_crops
    from activepose.nn.checkpoint import atomic_save

    torch.manual_seed(0)
    model = MECNet(TINY).eval()
    # No randomness in the held-out IoU: chunks must give exactly what one pass gives.
    assert evaluate_crops(model, crops, chunk=3)["mask_iou"] == pytest.approx(
        evaluate_crops(model, crops, chunk=len(crops))["mask_iou"], abs=1e-12)
    assert 0 < calibrate_cov(model, crops, chunk=3) < float("inf")

    both = [tiny_dataset, tiny_gear_dataset]
    cfg = TrainConfig(max_steps=1, batch=4, **QUIET)
    train_mecnet(both, tmp_path / "gm.pt", cfg, TINY, CropSetConfig(crop=64))
    assert calibrate_checkpoint(both, tmp_path / "gm.pt", progress=False) > 0  # both parts' held-out scenes
    train_mecnet(tiny_dataset, tmp_path / "zm.pt", cfg, TINY, CropSetConfig(crop=64))
    with pytest.raises(ValueError, match="holds part 'gear'"):
        calibrate_checkpoint(both, tmp_path / "zm.pt", progress=False)

    # A run stopped between its last step and the calibration leaves a checkpoint without Σ_u's scale:
    # exporting it would ship Σ_u ~100x too small, so it is refused until calibrated.
    det_cfg = CenterNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), head_width=8, image_size=(160, 128))
    train_detector(tiny_dataset, tmp_path / "zd.pt", cfg, det_cfg)
    ck = load_file(tmp_path / "zm.pt")
    del ck["cov_scale"], ck["progress"]["held_out"]
    atomic_save(ck, tmp_path / "zm.pt")
    with pytest.raises(ValueError, match="zm.pt: MEC-Net checkpoint without a Σ_u calibration"):
        export_weights(tmp_path / "zd.pt", tmp_path / "zm.pt", tmp_path / "zigzag.pt")
    scale = calibrate_checkpoint(tiny_dataset, tmp_path / "zm.pt", progress=False)
    ck = load_file(tmp_path / "zm.pt")
    assert ck["cov_scale"] == scale and 0 <= ck["progress"]["held_out"]["mask_iou"] <= 1
    w = export_weights(tmp_path / "zd.pt", tmp_path / "zm.pt", tmp_path / "zigzag.pt")
    assert w["mecnet"]["cov_scale"] == scale


def test_mecnet_loss_weights_are_used_recorded_and_checked(tiny_dataset, tmp_path):
    cfg = TrainConfig(max_steps=2, batch=4, **QUIET)
    train_mecnet(tiny_dataset, tmp_path / "m.pt", cfg, TINY, CropSetConfig(crop=64), loss_weights=(1.0, 0.5, 4.0))
    assert load_file(tmp_path / "m.pt")["loss_weights"] == [1.0, 0.5, 4.0]
    more = TrainConfig(max_steps=3, batch=4, **QUIET)
    with pytest.raises(ValueError, match="loss_weights differs"):  # a resume is the same run, or an error
        train_mecnet(tiny_dataset, tmp_path / "m.pt", more, TINY, CropSetConfig(crop=64), resume=True)
    p = train_mecnet(tiny_dataset, tmp_path / "m.pt", more, TINY, CropSetConfig(crop=64), resume=True,
                     loss_weights=(1.0, 0.5, 4.0))
    assert p["steps"] == 3
    for bad in ((1.0, -1.0, 1.0), (0.0, 0.0, 0.0), (1.0, float("nan"), 1.0), (1.0, 1.0)):
        with pytest.raises(ValueError, match="loss_weights"):
            train_mecnet(tiny_dataset, tmp_path / "x.pt", cfg, TINY, CropSetConfig(crop=64), loss_weights=bad)
    assert not (tmp_path / "x.pt").exists()


def test_the_vote_point_is_recorded_checked_on_resume_and_reaches_the_front_end(tiny_dataset, tmp_path):
    import numpy as np

    from activepose.detect.centernet import CenterNetConfig
    from activepose.detect.train import train_detector
    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.pipeline import LearnedFrontEnd

    cfg = TrainConfig(max_steps=2, batch=4, **QUIET)
    train_mecnet(tiny_dataset, tmp_path / "m.pt", cfg, TINY, CropSetConfig(crop=64), vote_point="centroid")
    assert load_file(tmp_path / "m.pt")["vote_point"] == "centroid"
    more = TrainConfig(max_steps=3, batch=4, **QUIET)
    with pytest.raises(ValueError, match="vote_point differs"):  # the crops' default is the origin
        train_mecnet(tiny_dataset, tmp_path / "m.pt", more, TINY, CropSetConfig(crop=64), resume=True)
    with pytest.raises(ValueError, match="box_jitter differs"):  # other crops would be another run
        train_mecnet(tiny_dataset, tmp_path / "m.pt", more, TINY, CropSetConfig(crop=64, box_jitter=0.15),
                     resume=True, vote_point="centroid")
    det_cfg = CenterNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), head_width=8, image_size=(160, 128))
    train_detector(tiny_dataset, tmp_path / "det.pt", TrainConfig(max_steps=1, batch=2, **QUIET), det_cfg)
    export_weights(tmp_path / "det.pt", tmp_path / "m.pt", tmp_path / "w.pt")
    pred = FramePredictor.load(tmp_path / "w.pt")
    assert pred.vote_point == "centroid" and FramePredictor.load().vote_point == "origin"  # shipped: the origin
    model = builtin_part("zigzag")
    fe = LearnedFrontEnd(pred, None, model=model)
    np.testing.assert_allclose(fe.center_o, model.mesh.centroid)
    assert np.linalg.norm(fe.center_o) > 1e-3
    with pytest.raises(ValueError, match="centroid"):
        LearnedFrontEnd(pred, None)
    with pytest.raises(ValueError, match="vote point"):
        model.vote_point("tip")
    from activepose.nn.checkpoint import atomic_save

    w = load_file(tmp_path / "w.pt")
    w["mecnet"]["vote_point"] = "tip"
    atomic_save(w, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match=r"bad\.pt: MEC-Net votes for an unknown point 'tip'"):
        FramePredictor.load(tmp_path / "bad.pt")


def test_bf16_autocast_only_where_the_cpu_computes_it(monkeypatch, caplog, tmp_path):
    """Emulated bf16 (an AVX2-only CPU) made training steps 12× slower than fp32; the default asks the CPU."""
    assert TrainConfig().bf16 is None
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert bf16_is_native("cpu") is False
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True)
    assert bf16_is_native("cpu") is True
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    model = MECNet(TINY)
    x = torch.randn(2, 3, 64, 64)
    seen = []

    def loss_fn(out, _):
        seen.append(out.mask.dtype)
        return out.mask.float().pow(2).mean(), {}

    with caplog.at_level("INFO", logger="activepose.nn.train"):
        fit(model, lambda g: (x, None), loss_fn, TrainConfig(max_steps=1, **QUIET), tmp_path / "ck.pt", {"kind": "t"})
    assert seen == [torch.float32] and "fp32" in caplog.text


def test_calibration_runs_in_the_precision_inference_uses(crops, monkeypatch):
    """Σ_u is calibrated on crops run as the predictor runs them: bf16 only where the CPU computes it."""
    model = MECNet(TINY)
    conv = next(m for m in model.modules() if isinstance(m, torch.nn.Conv2d))
    seen = []
    conv.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    for amx, dtype in ((False, torch.float32), (True, torch.bfloat16)):
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda amx=amx: amx)
        seen.clear()
        prob, edge, fld = _run_crops(model, crops, batch=16)
        assert set(seen) == {dtype}
        assert prob.dtype == edge.dtype == fld.dtype == torch.float32 and prob.device.type == "cpu"
        assert prob.shape == (len(crops), 64, 64) and fld.shape == (len(crops), 2, 64, 64)


def test_targets_travel_with_the_batch():
    """A batch's targets (nested tuples / lists / dicts of tensors) go to the training device with its inputs."""
    t = (torch.zeros(2), [torch.ones(1), 3], {"reg": torch.ones(2, dtype=torch.bool)}, "name")
    got = _to_device(t, torch.device("cpu"))
    assert isinstance(got, tuple) and isinstance(got[1], list) and got[1][1] == 3 and got[3] == "name"
    assert torch.equal(got[0], t[0]) and got[2]["reg"].dtype == torch.bool
    if torch.cuda.is_available():  # on a GPU machine: they really move
        assert _to_device(t, torch.device("cuda"))[0].device.type == "cuda"


def test_zero_steps_keep_the_initial_weights(tmp_path):
    """``max_steps=0`` once meant "no limit" (0 is falsy) and trained for the whole time budget."""
    model = MECNet(TINY)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    x = torch.randn(2, 3, 64, 64)
    prog = fit(model, lambda g: (x, None), lambda out, _: (out.mask.float().pow(2).mean(), {}),
               TrainConfig(max_steps=0, minutes=0.05, **QUIET), tmp_path / "ck.pt", {"kind": "t"})
    assert prog["steps"] == 0
    state = load_file(tmp_path / "ck.pt")["state"]
    assert all(torch.equal(state[k], before[k]) for k in before)
    with pytest.raises(ValueError, match="max_steps"):
        TrainConfig(max_steps=-1)


def test_a_run_stopped_between_checkpoints_resumes_to_the_same_weights(crops, tmp_path):
    """A step budget, stopped after its 7th step (a checkpoint after every step) and resumed, ends with the
    weights of the run that was never stopped: model, optimiser and sampler state travel in the checkpoint."""
    sample = _crop_sampler(crops, 4, AugmentConfig(), 64)
    cfg = TrainConfig(max_steps=12, lr=3e-3, checkpoint_every_s=0.0, **QUIET)
    meta = {"kind": "mecnet", "part": "zigzag", "arch": {}}

    def loss_fn(out, t):
        return mecnet_loss(out, *t)

    def run(ck, stop_at=None, resume=False):
        torch.manual_seed(0)
        model = MECNet(TINY)
        calls = []

        def sampler(gen):
            calls.append(1)
            if stop_at is not None and len(calls) > stop_at:
                raise KeyboardInterrupt  # what kill -9 leaves: the last checkpoint
            return sample(gen)

        fit(model, sampler, loss_fn, cfg, ck, meta, resume=resume)
        return load_file(ck)["state"]

    whole = run(tmp_path / "whole.pt")
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "stopped.pt", stop_at=7)
    assert load_file(tmp_path / "stopped.pt")["progress"]["steps"] == 7
    resumed = run(tmp_path / "stopped.pt", resume=True)
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)


def test_a_narrower_decoder_trains_from_the_wide_one(tiny_dataset, tmp_path):
    from dataclasses import asdict, replace

    from activepose.net.mecnet import narrow_decoder_state
    from activepose.nn.checkpoint import initial_state

    wide_ck = tmp_path / "wide.pt"
    train_mecnet(tiny_dataset, wide_ck, TrainConfig(max_steps=2, batch=4, **QUIET), TINY, CropSetConfig(crop=64))
    narrow_cfg = replace(TINY, decoder_width=4)
    got = initial_state(wide_ck, "mecnet", asdict(narrow_cfg), adapt=lambda st, a: narrow_decoder_state(st, TINY, 4))
    assert got["head.weight"].shape[1] == 4
    p = train_mecnet(tiny_dataset, tmp_path / "narrow.pt", TrainConfig(max_steps=1, batch=4, **QUIET), narrow_cfg,
                     CropSetConfig(crop=64), init=wide_ck)
    assert p["steps"] == 1 and load_file(tmp_path / "narrow.pt")["arch"]["decoder_width"] == 4
    with pytest.raises(ValueError, match="differs"):  # wider than the file's: nothing to start from
        train_mecnet(tiny_dataset, tmp_path / "w16.pt", TrainConfig(max_steps=1, batch=4, **QUIET),
                     replace(TINY, decoder_width=16), CropSetConfig(crop=64), init=wide_ck)
