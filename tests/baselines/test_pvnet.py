"""The PVNet baseline: keypoints, the keypoint-field targets of real rendered crops, voting and PnP on exact fields,
the network's start from MEC-Net, a tiny training run with resume and export, the clear error where no weights
are given (none are shipped), and the inputs it refuses."""

import gzip

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from activepose.baselines import SingleViewEstimator, ViewInput
from activepose.baselines.methods import require
from activepose.baselines.pvnet import (
    PVNet,
    PVNetNetwork,
    export_pvnet_weights,
    farthest_point_sampling,
    keypoint_pose,
    load_pvnet,
    pvnet_arch,
    pvnet_keypoints,
    vote_keypoints,
)
from activepose.baselines.pvnet_train import dataset_model, init_from_mecnet, train_pvnet
from activepose.errors import InputError
from activepose.estimate import Measurements
from activepose.geometry import se3, so3
from activepose.geometry.camera import project, scale_K
from activepose.net.checkpoint import build_network, shipped_weights
from activepose.net.data import (
    CropSetConfig,
    build_crop_set,
    crop_tensor,
    crop_to_image,
    field_targets,
    project_to_crop,
    square_windows,
)
from activepose.net.mecnet import MECNetConfig
from activepose.nn.checkpoint import atomic_save, load_file, pack_state
from activepose.objects import builtin_part
from activepose.pipeline.frontend import FrameMeasurement
from activepose.render import RenderItem, make_renderer
from activepose.synth import default_K


@pytest.fixture(scope="module")
def zigzag():
    return builtin_part("zigzag")


def _frame(boxes, K, size):
    """A FrameMeasurement with detection boxes only (what PVNet reads of it), e.g. ground-truth boxes."""
    n = len(boxes)
    return FrameMeasurement(Measurements(0.5 * (boxes[:, :2] + boxes[:, 2:]), np.tile(np.eye(2), (n, 1, 1))),
                            np.asarray(boxes, float), np.ones(n), np.ones(n), size, K, {})


# ---------------------------------------------------------------------------- keypoints


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(2, 12), st.one_of(st.none(), st.integers(0, 100)))
def test_farthest_point_sampling_picks_the_farthest_point_each_time(seed, k, start):
    X = np.random.default_rng(seed).normal(size=(60, 3)) * [1.0, 0.5, 0.2]
    idx = farthest_point_sampling(X, k, seed=start)
    assert len(set(idx.tolist())) == k
    for j in range(1, k):  # the slow definition: the next pick maximises the distance to the picks so far
        d = np.min(np.linalg.norm(X[:, None] - X[idx[:j]][None], axis=-1), axis=1)
        assert d[idx[j]] == pytest.approx(d.max())
    if start is None:
        c = 0.5 * (X.min(0) + X.max(0))
        assert idx[0] == np.argmax(np.linalg.norm(X - c, axis=1))
    np.testing.assert_array_equal(idx, farthest_point_sampling(X, k, seed=start))  # deterministic


def test_keypoints_lie_on_the_surface_spread_out_centre_last(zigzag):
    kp = pvnet_keypoints(zigzag)
    assert kp.shape == (9, 3)
    pts = zigzag.points
    np.testing.assert_allclose(kp[-1], 0.5 * (pts.min(0) + pts.max(0)), atol=1e-15)
    np.testing.assert_allclose(kp[-1], zigzag.bounds.mean(0), atol=1e-4)  # the surface samples span the mesh
    assert all(np.min(np.linalg.norm(zigzag.points - p, axis=1)) == 0.0 for p in kp[:-1])
    d = np.linalg.norm(kp[:-1, None] - kp[None, :-1], axis=-1)
    assert d[~np.eye(8, dtype=bool)].min() > 0.15 * zigzag.diameter
    with pytest.raises(InputError, match="k must be"):
        farthest_point_sampling(zigzag.points, 0)


# ---------------------------------------------------------------------------- targets


def test_keypoint_targets_of_rendered_crops_point_at_the_projected_keypoints(tiny_dataset):
    S = 64
    cs = build_crop_set(tiny_dataset, CropSetConfig(crop=S), scenes=[0], progress=False)
    model = dataset_model(tiny_dataset)
    kp = pvnet_keypoints(model)
    pts = project_to_crop(kp, cs.T_c_o, cs.K, cs.window, S)  # (N, 9, 2)
    # the shared projection gives MEC-Net's centre target (the origin) too
    np.testing.assert_allclose(project_to_crop(np.zeros((1, 3)), cs.T_c_o, cs.K, cs.window, S)[:, 0], cs.center,
                               atol=1e-3)
    img_pts = crop_to_image(pts, cs.window, S)
    p_c = np.einsum("nij,pj->npi", cs.T_c_o[:, :3, :3], kp) + cs.T_c_o[:, None, :3, 3]
    np.testing.assert_allclose(img_pts, project(cs.K[:, None], p_c), atol=1e-6)
    # Geometry: render the part alone at each crop's pose and K; its silhouette holds the crop's visible mask
    # (the pose is the one the crop was rendered with) and, rendered 4× finer, the surface keypoints' images.
    H, W, up = 128, 160, 4
    r, fine = make_renderer("auto", W, H, near=0.05, far=3.0), make_renderer("auto", up * W, up * H, near=0.05, far=3.0)
    try:
        r.add_mesh("p", model.mesh)
        fine.add_mesh("p", model.mesh)
        for n in range(len(cs)):
            sil = (r.render(cs.K[n], [RenderItem("p", cs.T_c_o[n], 1)]).instance == 1).astype(np.float32)
            sil_c = crop_tensor(torch.from_numpy(sil)[None, None], cs.window[n:n + 1], S)[0, 0].numpy() > 0.5
            assert (cs.mask[n] & ~sil_c).sum() <= 0.03 * max(cs.mask[n].sum(), 1)
            sil4 = fine.render(scale_K(cs.K[n], up), [RenderItem("p", cs.T_c_o[n], 1)]).instance == 1
            dist = ndimage.distance_transform_edt(~sil4)  # fine pixels to the silhouette
            xy = np.round((img_pts[n, :-1] + 0.5) * up - 0.5).astype(int)
            inside = (xy >= 0).all(1) & (xy[:, 0] < up * W) & (xy[:, 1] < up * H)
            assert inside.sum() >= 6 and dist[xy[inside, 1], xy[inside, 0]].max() <= 1.5, n
    finally:
        r.release()
        fine.release()
    # The targets: channels (x_k, y_k) are unit vectors along the ray from each pixel to keypoint k.
    f = field_targets(torch.from_numpy(pts).float(), S).numpy()  # (N, 18, S, S)
    assert f.shape == (len(cs), 18, S, S)
    yy, xx = np.mgrid[:S, :S].astype(float)
    for k in range(9):
        v = f[:, 2 * k:2 * k + 2]
        d = np.stack([pts[:, k, 0, None, None] - xx, pts[:, k, 1, None, None] - yy], 1)
        m = cs.mask & (np.linalg.norm(d, axis=1) > 0.5)
        np.testing.assert_allclose(np.linalg.norm(v, axis=1)[m], 1.0, atol=1e-5)
        cross = (v[:, 0] * d[:, 1] - v[:, 1] * d[:, 0])[m]
        assert np.abs(cross).max() < 1e-3 and ((v * d).sum(1)[m] > 0).all()
        np.testing.assert_array_equal(v, field_targets(torch.from_numpy(pts[:, k]).float(), S).numpy())


# ---------------------------------------------------------------------------- voting and PnP


def test_voting_exact_fields_recovers_the_keypoints_and_pnp_the_pose(zigzag):
    W, H = 640, 480
    K = default_K(W, H)
    kp = pvnet_keypoints(zigzag)
    S = 128
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    r.add_mesh("p", zigzag.mesh)
    try:
        for i, (rv, t) in enumerate((([0.4, -0.9, 0.3], [0.03, -0.02, 0.5]), ([2.0, 0.5, -1.0], [-0.05, 0.04, 0.62]))):
            T = se3.make_T(so3.exp(np.array(rv)), t)
            sil = r.render(K, [RenderItem("p", T, 1)]).instance == 1
            ys, xs = np.nonzero(sil)
            win = square_windows(np.array([[xs.min(), ys.min(), xs.max() + 1.0, ys.max() + 1.0]]), 1.22)
            prob = crop_tensor(torch.from_numpy(sil.astype(np.float32))[None, None], win, S)[:, 0]
            pts = project_to_crop(kp, T[None], K[None], win, S)
            field = field_targets(torch.from_numpy(pts).float(), S)
            uv, cov, ok = vote_keypoints(prob, field, generator=torch.Generator().manual_seed(i))
            assert uv.shape == (1, 9, 2) and cov.shape == (1, 9, 2, 2) and ok.all()
            np.testing.assert_allclose(uv[0], pts[0], atol=2e-3)  # crop px
            uv_img = crop_to_image(uv, win, S)[0]
            T_est, inl = keypoint_pose(kp, uv_img, cov[0] * (win[0, 2] / S) ** 2, ok[0], K)
            assert inl.all()
            assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 1e-3 * 0.05  # m: 50 µm
            assert so3.angle_between(T_est[:3, :3], T[:3, :3]) < 1e-3
    finally:
        r.release()


def test_keypoint_pose_drops_a_wrong_keypoint_and_refuses_too_few(zigzag):
    K = default_K(640, 480)
    kp = pvnet_keypoints(zigzag)
    T = se3.make_T(so3.exp(np.array([0.3, 0.2, -0.4])), [0.0, 0.01, 0.55])
    uv = project(K, kp @ T[:3, :3].T + T[:3, 3])
    cov = np.tile(np.eye(2), (9, 1, 1))
    bad = uv.copy()
    bad[2] += [30.0, -20.0]  # an occluded keypoint voted far off
    T_est, inl = keypoint_pose(kp, bad, cov, np.ones(9, bool), K)
    assert inl.tolist() == [True, True, False] + [True] * 6
    assert np.linalg.norm(T_est[:3, 3] - T[:3, 3]) < 1e-6
    ok = np.zeros(9, bool)
    ok[:5] = True
    assert keypoint_pose(kp, uv, cov, ok, K)[0] is None  # 5 valid < min_keypoints 6


# ---------------------------------------------------------------------------- network and training


def test_network_starts_as_mecnet_where_the_shapes_match():
    w = load_file(shipped_weights("builtin"))
    mec = build_network("mecnet", w["mecnet"]["arch"], w["mecnet"]["state"])
    net = PVNetNetwork(mec.cfg, 9)
    assert init_from_mecnet(net, w["mecnet"]["state"]) == ["head.weight", "head.bias"]
    net.eval()
    x = torch.randn(2, 3, 128, 128, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        a, b = net(x), mec(x)
    assert a.field.shape == (2, 18, 128, 128)
    torch.testing.assert_close(a.mask, b.mask)
    for k in range(9):
        torch.testing.assert_close(a.field[:, 2 * k:2 * k + 2], b.field)


def test_tiny_training_run_resumes_exports_and_loads(tiny_dataset, tmp_path, zigzag):
    torch.set_num_threads(1)
    run = tmp_path / "run"
    p = train_pvnet(tiny_dataset, run, max_steps=2, batch=4, progress=False)
    assert p["steps"] == 2 and {"median_px", "keypoint_median_px", "mask_iou"} <= set(p["held_out"])
    assert len(p["held_out"]["keypoint_median_px"]) == 9
    p = train_pvnet(tiny_dataset, run, max_steps=3, batch=4, resume=True, progress=False)
    assert p["steps"] == 3
    out = tmp_path / "pvnet_zigzag.pt"
    export_pvnet_weights(run / "pvnet.pt", out)
    assert out.stat().st_size < 0.7 * (run / "pvnet.pt").stat().st_size / 2  # int8 + gzip, no optimiser state
    net, kp, record = load_pvnet(out)
    np.testing.assert_allclose(kp, pvnet_keypoints(dataset_model(tiny_dataset)))
    assert record["part"] == "zigzag" and record["train"]["steps"] == 3
    est = PVNet(out, zigzag)  # the dataset's part and the built-in one: the same part, by name and model hash
    assert isinstance(est, SingleViewEstimator) and est.name == "pvnet" and not est.needs_depth


# ---------------------------------------------------------------------------- no weights shipped


@pytest.mark.parametrize("part", ["zigzag", "gear"])
def test_no_weights_is_an_input_error_naming_the_part_and_how_to_train_them(part):
    model = builtin_part(part)
    for make in (lambda: PVNet(None, model), lambda: PVNet.load(None, model)):
        with pytest.raises(InputError, match=f"no PVNet weights are shipped for part '{part}'") as e:
            make()
        assert all(w in str(e.value) for w in ("train_pvnet", "export_pvnet_weights", "--pvnet-weights"))


def test_require_refuses_cosypose_pvnet_before_any_work(tmp_path, zigzag):
    """``evaluate_dataset`` calls ``require`` before it reads a scene: without weights, or with a file that is no
    PVNet's or another part's, ``cosypose-pvnet`` fails there, and only that method needs them."""
    with pytest.raises(InputError, match="no PVNet weights are shipped for part 'zigzag'"):
        require(["cosypose-line2d-depth", "cosypose-pvnet"], zigzag)
    with pytest.raises(InputError, match="no PVNet weights are shipped for part 'zigzag'"):
        require(("cosypose-pvnet",), zigzag, None)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        require(["cosypose-pvnet"], zigzag, tmp_path / "missing.pt")
    with pytest.raises(InputError, match="builtin.pt.*not PVNet"):
        require(["cosypose-pvnet"], zigzag, shipped_weights("builtin"))
    net = PVNetNetwork(points=9)
    w = {"format": "activepose-net/1", "kind": "pvnet-weights", "part": "zigzag", "model_hash": zigzag.model_hash,
         "arch": pvnet_arch(MECNetConfig(), 9), "keypoints_o": pvnet_keypoints(zigzag).tolist(),
         "state": pack_state(net.state_dict())}
    atomic_save(w, tmp_path / "zigzag.pt")
    require(["cosypose-pvnet"], zigzag, tmp_path / "zigzag.pt")
    with pytest.raises(InputError, match="zigzag.pt.*not 'gear'"):
        require(["cosypose-pvnet"], builtin_part("gear"), tmp_path / "zigzag.pt")
    require(["cosypose-line2d-multiscale", "cosypose-line2d-depth"], zigzag)  # no PVNet: no weights needed


# ---------------------------------------------------------------------------- refused inputs


def test_corrupt_or_foreign_weights_are_input_errors_naming_the_file(tmp_path, zigzag):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x1f\x8b" + b"not really gzip" * 10)
    with pytest.raises(InputError, match="junk.pt"):
        PVNet(junk, zigzag)
    with pytest.raises(InputError, match="builtin.pt.*not PVNet"):
        PVNet(shipped_weights("builtin"), zigzag)  # MEC-Net's file
    net = PVNetNetwork(points=9)
    kp = pvnet_keypoints(zigzag)
    good = {"format": "activepose-net/1", "kind": "pvnet-weights", "part": "zigzag", "model_hash": zigzag.model_hash,
            "arch": pvnet_arch(MECNetConfig(), 9), "keypoints_o": kp.tolist(), "state": pack_state(net.state_dict())}
    nan = dict(good, state={**good["state"], "head.bias": torch.full((19,), float("nan"), dtype=torch.float16)})
    short = dict(good, keypoints_o=kp[:5].tolist())
    for name, w, msg in (("nan.pt", nan, "NaN"), ("short.pt", short, "keypoints_o"),
                         ("other.pt", dict(good, part="gear", model_hash="x"), "not 'zigzag'")):
        atomic_save(w, tmp_path / name)
        with pytest.raises(InputError, match=f"{name}.*{msg}"):
            PVNet(tmp_path / name, zigzag)
    cut = tmp_path / "cut.pt"
    atomic_save(good, tmp_path / "whole.pt")
    cut.write_bytes(gzip.compress((tmp_path / "whole.pt").read_bytes()[:5000]))  # a truncated download
    with pytest.raises(InputError, match="cut.pt"):
        PVNet(cut, zigzag)
    est = PVNet(tmp_path / "whole.pt", zigzag)
    K = default_K(640, 480)
    frame = _frame(np.array([[100.0, 100.0, 150.0, 140.0]]), K, (480, 640))
    with pytest.raises(InputError, match="no image"):
        est.candidates(ViewInput(np.eye(4), K, frame), 0)
    with pytest.raises(InputError, match="uint8"):
        ViewInput(np.eye(4), K, frame, image=np.zeros((480, 640, 3), np.float32))
    with pytest.raises(InputError, match=r"\(480, 640, 3\)"):
        ViewInput(np.eye(4), K, frame, image=np.zeros((240, 320, 3), np.uint8))
