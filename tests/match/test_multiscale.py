"""Multi-scale variant: templates at several distances matched on the raw crop; the `templates` command."""

import numpy as np
import pytest

from activepose.cli import main
from activepose.geometry import so3
from activepose.match import MultiScaleBank, StaleTemplateBank, TemplateBank, TemplateConfig
from activepose.objects import builtin_part
from activepose.render import RenderItem, edge_maps, make_renderer
from activepose.synth import default_K

W, H = 640, 480
K = default_K(W, H)


@pytest.fixture(scope="module")
def zigzag():
    return builtin_part("zigzag")


@pytest.fixture(scope="module")
def multi(zigzag):
    return MultiScaleBank.build(zigzag, K, distances=[0.4, 0.5, 0.62], config=TemplateConfig(n_views=120, n_inplane=24))


def test_raw_crop_matches_orientation_and_distance(multi, zigzag):
    assert len(multi) == len(multi.bank.distance) and set(np.unique(multi.bank.distance)) == {0.4, 0.5, 0.62}
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    try:
        r.add_mesh("p", zigzag.mesh)
        for k, z in ((300, 0.5), (1700, 0.5), (300, 0.4), (900, 0.62)):
            R = multi.bank.R_c_o[k]
            T = np.eye(4)
            T[:3, :3] = R
            T[:3, 3] = [0.03, -0.02, z]
            out = r.render(K, [RenderItem("p", T, 1)])
            e = edge_maps(out.depth, out.normals, out.instance)
            uv = K[:2, :2] @ T[:2, 3] / z + K[:2, 2]
            ms = multi.match(e, uv, K, top_k=3)
            # Far parts are small on the raw crop, where some views look alike (the reason for the canonical
            # re-crop): the right hypothesis is among the top 3, with its distance.
            err = [np.degrees(so3.angle_between(m.R_c_o, R)) for m in ms]
            best = int(np.argmin(err))
            assert err[best] < 10.0
            assert ms[best].distance == pytest.approx(z)
    finally:
        r.release()
    with pytest.raises(ValueError, match="focal"):
        multi.match(np.zeros((H, W)), (320.0, 240.0), default_K(1280, 960))
    assert multi.match(np.zeros((H, W)), (320.0, 240.0), K) == []


def test_multiscale_file_roundtrip(multi, zigzag, tmp_path):
    path = multi.save(tmp_path / "ms.npz")
    back = MultiScaleBank.load(path, model=zigzag)
    np.testing.assert_array_equal(back.distances, multi.distances)
    assert len(back) == len(multi) and back.focal == multi.focal
    single = TemplateBank.build(zigzag, 0.6, 64, TemplateConfig(n_views=20, n_inplane=4)).save(tmp_path / "one.npz")
    with pytest.raises(StaleTemplateBank, match="single-distance"):
        MultiScaleBank.load(single)


def test_templates_command_writes_a_loadable_bank(tmp_path, capsys):
    out = tmp_path / "gear.npz"
    assert main(["templates", "--part", "gear", "--out", str(out), "--views", "60", "--inplane", "12",
                 "--roi-size", "96", "--quiet"]) == 0
    bank = TemplateBank.load(out, model=builtin_part("gear"))
    assert bank.roi_size == 96 and bank.z_r == 0.6 and len(bank) > 0
    assert main(["templates", "--part", "no_such_part", "--out", str(out), "--quiet"]) == 2
