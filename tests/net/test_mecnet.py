"""Encoder and MEC-Net shapes, the loss, and bad inputs."""

import pytest
import torch

from activepose.net.mecnet import MECNet, MECNetConfig, mecnet_loss
from activepose.nn.resnet import ResNetConfig, ResNetEncoder

TINY = MECNetConfig(encoder=ResNetConfig(width=8, layers=(1, 1, 1, 1)), decoder_width=8, crop=64)


def test_full_width_encoder_is_resnet18_sized():
    enc = ResNetEncoder(ResNetConfig(width=64))
    n = sum(p.numel() for p in enc.parameters())
    assert n == 11_176_512  # torchvision's resnet18 without its fc layer
    half = sum(p.numel() for p in ResNetEncoder(ResNetConfig(width=32)).parameters())
    assert 0.2 < half / n < 0.3


def test_encoder_pyramid_shapes():
    feats = ResNetEncoder(ResNetConfig(width=8)).eval()(torch.zeros(2, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [(2, 8, 32, 48), (2, 8, 16, 24), (2, 16, 8, 12), (2, 32, 4, 6),
                                               (2, 64, 2, 3)]


@pytest.mark.parametrize("full_res", [False, True])
def test_mecnet_output_shapes(full_res):
    cfg = MECNetConfig(encoder=TINY.encoder, decoder_width=8, crop=64, full_res=full_res)
    out = MECNet(cfg).eval()(torch.zeros(3, 3, 64, 64))
    assert out.mask.shape == (3, 64, 64) and out.edge.shape == (3, 64, 64) and out.field.shape == (3, 2, 64, 64)


def test_bad_crop_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="crops"):
        MECNet(TINY)(torch.zeros(1, 3, 96, 96))
    with pytest.raises(ValueError):
        MECNetConfig(crop=100)


def _square_targets(n: int = 2, size: int = 64):
    """A (20 px) square mask with one edge row, and a zero field: MEC-Net targets of ``n`` crops."""
    mask = torch.zeros(n, size, size)
    mask[:, 20:40, 20:40] = 1
    edge = torch.zeros(n, size, size)
    edge[:, 20, 20:40] = 1
    return mask, edge, torch.zeros(n, 2, size, size)


def test_loss_parts_and_mask_weighting():
    out = MECNet(TINY)(torch.randn(2, 3, 64, 64))
    mask, edge, field = _square_targets()
    total, parts = mecnet_loss(out, mask, edge, field)
    assert set(parts) == {"mask", "edge", "field"} and torch.isfinite(total)
    # The field loss ignores pixels off the mask.
    field2 = field.clone()
    field2[:, :, :5, :5] = 9.0
    assert mecnet_loss(out, mask, edge, field2)[1]["field"] == pytest.approx(parts["field"])


def test_loss_weights_scale_each_term():
    out = MECNet(TINY)(torch.randn(2, 3, 64, 64))
    mask, edge, _ = _square_targets()
    total, parts = mecnet_loss(out, mask, edge, torch.randn(2, 2, 64, 64), weights=(0.5, 2.0, 7.0))
    assert parts["field"] > 0
    expected = 0.5 * parts["mask"] + 2.0 * parts["edge"] + 7.0 * parts["field"]
    assert float(total.detach()) == pytest.approx(expected, rel=1e-5)


def test_a_narrowed_decoder_is_the_wide_one_where_the_dropped_channels_are_dead():
    from dataclasses import replace

    from activepose.net.mecnet import _DECODER, narrow_decoder_state

    torch.manual_seed(0)
    cfg = TINY
    wide = MECNet(cfg).eval()
    bns = [getattr(wide, name).body[j][1] for name, _ in _DECODER for j in (0, 1)]
    for bn in bns:  # trained-looking statistics, so a wrong channel shows in the outputs
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.2, 0.2)
        bn.running_mean.uniform_(-0.1, 0.1)
        bn.running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 3, 64, 64)
    same = MECNet(cfg).eval()
    same.load_state_dict(narrow_decoder_state(wide.state_dict(), cfg, 8))
    with torch.no_grad():
        assert torch.equal(same.head_maps(x), wide.head_maps(x))
        # a channel whose batch norm gives 0 (γ = β = 0) is 0 after the ReLU: dropping it changes nothing
        for (_, mult), pair in zip(_DECODER, zip(bns[::2], bns[1::2], strict=True), strict=True):
            for bn in pair:
                drop = torch.randperm(bn.weight.shape[0])[: bn.weight.shape[0] - mult * 4]
                bn.weight.data[drop] = 0.0
                bn.bias.data[drop] = 0.0
        narrow = MECNet(replace(cfg, decoder_width=4)).eval()
        narrow.load_state_dict(narrow_decoder_state(wide.state_dict(), cfg, 4))
        assert sum(p.numel() for p in narrow.parameters()) < sum(p.numel() for p in wide.parameters())
        torch.testing.assert_close(narrow.head_maps(x), wide.head_maps(x), atol=1e-5, rtol=1e-4)
    with pytest.raises(ValueError, match="decoder width 16"):
        narrow_decoder_state(wide.state_dict(), cfg, 16)
