"""Renderer backends against geometry: DESIGN §2 pixel convention, metric depth, backend agreement."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from activepose.render import Material, RenderItem, edge_map_reference, edge_maps, make_renderer

K = np.array([[600.0, 0.0, 319.3], [0.0, 610.0, 241.7], [0.0, 0.0, 1.0]])
W, H = 320, 240
K_small = K.copy()
K_small[:2] *= 0.5
K_small[0, 2], K_small[1, 2] = 161.37, 118.82  # deliberately fractional principal point


@pytest.fixture(scope="module")
def backends():
    out = {}
    for name in ("gl", "tiny"):
        r = make_renderer(name, W, H)
        r.add_mesh("sphere", trimesh.creation.icosphere(subdivisions=5, radius=0.03))
        r.add_mesh("box", trimesh.creation.box((0.05, 0.03, 0.02)))
        r.add_mesh("plane", trimesh.creation.box((0.4, 0.4, 0.01)))
        out[name] = r
    return out


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _scene(n=6, seed=0):
    rng = np.random.default_rng(seed)
    items = []
    for i in range(n):
        R = Rotation.random(random_state=seed * 100 + i).as_matrix()
        t = [rng.uniform(-0.08, 0.08), rng.uniform(-0.06, 0.06), rng.uniform(0.4, 0.6)]
        items.append(RenderItem("box" if i % 2 else "sphere", _T(R, t), i + 1))
    return items


@pytest.mark.parametrize("backend", ["gl", "tiny"])
def test_centred_sphere_projects_on_principal_point(backends, backend):
    r = backends[backend]
    out = r.render(K_small, [RenderItem("sphere", _T(np.eye(3), [0, 0, 0.35]), 1)])
    ys, xs = np.nonzero(out.instance == 1)
    assert len(xs) > 1000
    assert abs(xs.mean() - K_small[0, 2]) < 0.1
    assert abs(ys.mean() - K_small[1, 2]) < 0.1


@pytest.mark.parametrize("backend", ["gl", "tiny"])
def test_depth_matches_ray_casts(backends, backend):
    r = backends[backend]
    items = _scene(4, seed=1)
    out = r.render(K_small, items)
    meshes = {"sphere": trimesh.creation.icosphere(subdivisions=5, radius=0.03),
              "box": trimesh.creation.box((0.05, 0.03, 0.02))}
    scene = trimesh.util.concatenate([meshes[it.mesh_key].copy().apply_transform(it.T_c_o) for it in items])
    fg = np.argwhere(out.instance > 0)
    rng = np.random.default_rng(0)
    pix = fg[rng.choice(len(fg), 300, replace=False)]
    # Interior pixels only: at a silhouette, a pixel-centre ray may graze the other side.
    inner = [(y, x) for y, x in pix if (out.instance[y - 1:y + 2, x - 1:x + 2] == out.instance[y, x]).all()]
    v, u = np.array(inner).T
    d = np.stack([(u - K_small[0, 2]) / K_small[0, 0], (v - K_small[1, 2]) / K_small[1, 1], np.ones(len(u))], 1)
    loc, idx_ray, _ = scene.ray.intersects_location(np.zeros_like(d), d, multiple_hits=False)
    z_ray = np.full(len(u), np.nan)
    z_ray[idx_ray] = loc[:, 2]
    err = np.abs(out.depth[v, u] - z_ray)
    assert np.nanmax(err) < 1e-4, f"max depth error {np.nanmax(err) * 1e3:.3f} mm"
    assert np.isfinite(z_ray).mean() > 0.95


def test_backends_agree_on_instances(backends):
    items = _scene(6, seed=2)
    a = backends["gl"].render(K_small, items).instance
    b = backends["tiny"].render(K_small, items).instance
    for i in range(1, 7):
        ma, mb = a == i, b == i
        if ma.sum() < 50:
            continue
        assert (ma & mb).sum() / (ma | mb).sum() > 0.99


def test_gl_normals_are_unit_and_face_camera(backends):
    out = backends["gl"].render(K_small, _scene(4, seed=3))
    fg = out.instance > 0
    n = out.normals[fg]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-3)
    # A box face seen from the camera: normal points against the viewing ray.
    v, u = np.nonzero(fg)
    rays = np.stack([(u - K_small[0, 2]) / K_small[0, 0], (v - K_small[1, 2]) / K_small[1, 1], np.ones(len(u))], 1)
    assert (np.einsum("ij,ij->i", n, rays) <= 1e-3).mean() > 0.999


def test_masks_unoccluded_cover_visible(backends):
    items = _scene(6, seed=4)
    for r in backends.values():
        out = r.render(K_small, items)
        masks = r.render_masks(K_small, items)
        for i, m in enumerate(masks):
            vis = out.instance == i + 1
            assert not (vis & ~m).any()  # what is visible lies inside the full silhouette


def test_transparent_and_metal_materials_render(backends):
    r = backends["gl"]
    T = _T(np.eye(3), [0, 0, 0.4])
    back = RenderItem("plane", _T(np.eye(3), [0, 0, 0.6]), 2, Material(albedo=(0.9, 0.2, 0.1), noise=0.5))
    glass = r.render(K_small, [RenderItem("sphere", T, 1, Material(transparency=0.9)), back])
    matte = r.render(K_small, [RenderItem("sphere", T, 1, Material(specular=0.02)), back])
    m = glass.instance == 1
    # The red box behind shows through glass, not through the matte sphere.
    red_glass = glass.rgb[m][:, 0].astype(float) - glass.rgb[m][:, 2]
    red_matte = matte.rgb[m][:, 0].astype(float) - matte.rgb[m][:, 2]
    assert red_glass.mean() > red_matte.mean() + 20
    metal = r.render(K_small, [RenderItem("sphere", T, 1, Material(specular=1.0, shininess=200, metallic=1))])
    assert metal.rgb[metal.instance == 1].max() >= 250  # a sharp, saturated highlight


def test_unregistered_mesh_and_bad_id(backends):
    r = backends["gl"]
    with pytest.raises(KeyError, match="nope"):
        r.render(K_small, [RenderItem("nope", np.eye(4), 1)])
    with pytest.raises(ValueError, match="instance ids"):
        r.render(K_small, [RenderItem("box", _T(np.eye(3), [0, 0, 0.4]), 0)])


def test_edge_maps_fast_matches_reference(backends):
    out = backends["gl"].render(K_small, _scene(6, seed=5))
    sl = (slice(40, 200), slice(60, 260))
    fast = edge_maps(out.depth[sl], out.normals[sl], out.instance[sl])
    ref = edge_map_reference(out.depth[sl], out.normals[sl], out.instance[sl])
    assert fast.sum() > 100
    np.testing.assert_array_equal(fast, ref)


def test_edge_map_of_box_has_silhouette_and_creases(backends):
    R = Rotation.from_euler("xyz", [30, 40, 10], degrees=True).as_matrix()
    out = backends["gl"].render(K_small, [RenderItem("box", _T(R, [0, 0, 0.35]), 1)])
    e = edge_maps(out.depth, out.normals, out.instance)
    fg = out.instance == 1
    border = fg & ~np.pad(fg, 1)[2:, 1:-1] | fg & ~np.pad(fg, 1)[:-2, 1:-1]
    assert e[border].all()  # every silhouette pixel is an edge
    interior_edges = e & fg & ~border
    assert interior_edges.sum() > 50  # the visible box creases


def test_edge_maps_shape_error():
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        edge_maps(np.zeros((4, 4)), np.zeros((4, 5, 3)), np.zeros((4, 4), int))


@pytest.mark.parametrize("backend", ["gl", "tiny"])
def test_background_colour_leaves_ids_and_depth_empty(backends, backend):
    out = backends[backend].render(K_small, [RenderItem("sphere", _T(np.eye(3), [0, 0, 0.35]), 1)],
                                   background=(0.3, 0.5, 0.7))
    empty = out.instance != 1
    assert (out.instance[empty] == 0).all() and (out.depth[empty] == 0).all()
    np.testing.assert_allclose(out.rgb[empty].mean(0), [0.3 * 255, 0.5 * 255, 0.7 * 255], atol=2)


def test_two_gl_renderers_in_one_process_keep_their_own_context():
    a = make_renderer("gl", 64, 48)
    a.add_mesh("m", trimesh.creation.icosphere(subdivisions=2, radius=0.03))
    b = make_renderer("gl", 96, 72)  # created later: becomes the current context
    b.add_mesh("m", trimesh.creation.box((0.06, 0.06, 0.06)))
    K_a = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    item = RenderItem("m", _T(np.eye(3), [0, 0, 0.3]), 1)
    sphere = a.render(K_a, [item]).instance == 1
    box = b.render(K_a * [[1.5], [1.5], [1]], [item]).instance == 1
    assert sphere.shape == (48, 64) and box.shape == (72, 96)
    # a's silhouette is a disc (no pixel in the corners of its bounding box), b's a square.
    ys, xs = np.nonzero(sphere)
    assert not sphere[ys.min(), xs.min()] and box[np.nonzero(box)[0].min(), np.nonzero(box)[1].min()]
