"""World randomisation: dense piles, distractor objects, random cameras and lights, both renderers."""

import json

import numpy as np
import pytest
from PIL import Image
from scipy.ndimage import binary_dilation

from activepose.geometry.camera import project
from activepose.objects import builtin_part
from activepose.render import Light, Material, RenderItem, make_renderer
from activepose.synth import BinSpec, SynthConfig, generate_dataset, recorded_bin, render_scene
from activepose.synth.randomize import random_lights

SMALL = dict(width=160, height=120, views=2)


@pytest.fixture(scope="module")
def zigzag():
    return builtin_part("zigzag")


@pytest.fixture(scope="module")
def dense(zigzag):
    """A dense world scene with six distractors, rendered by OpenGL."""
    cfg = SynthConfig(randomise="world", pile="dense", distractors=(6, 6), renderer="gl", seed=1, **SMALL)
    return render_scene(zigzag, cfg, 0, None)


def test_world_dataset_is_byte_identical_for_a_seed(zigzag, tmp_path):
    cfg = SynthConfig(randomise="world", pile="dense", distractors=(2, 3), seed=4, image_format="png", **SMALL)
    files = []
    for name in ("a", "b"):
        generate_dataset(zigzag, tmp_path / name, cfg, workers=1, progress=False)
        files.append({p.relative_to(tmp_path / name): p.read_bytes() for p in sorted((tmp_path / name).rglob("*"))
                      if p.is_file() and p.name != "dataset_info.json"})  # that one holds timings
    assert files[0].keys() == files[1].keys() and len(files[0]) > 20
    for k in files[0]:
        assert files[0][k] == files[1][k], k
    scene = tmp_path / "a" / "000000"
    record = json.loads((scene / "scene_synth.json").read_text())
    assert record["pile"] == "dense" and 2 <= len(record["distractors"]) <= 3
    # Bins differ per scene: the dataset names none, each scene its own.
    assert recorded_bin(tmp_path / "a") is None
    assert recorded_bin(scene) == BinSpec(**record["bin"]) != cfg.bin
    gt = json.loads((scene / "scene_gt.json").read_text())
    world = json.loads((scene / "scene_gt_world.json").read_text())
    assert all(len(v) == len(world) for v in gt.values())  # distractors are no instances


def test_default_dataset_records_its_one_bin(zigzag, tmp_path):
    generate_dataset(zigzag, tmp_path / "d", SynthConfig(parts=(2, 3), **SMALL), progress=False)
    assert recorded_bin(tmp_path / "d") == recorded_bin(tmp_path / "d" / "000000") == BinSpec()


def test_dense_pile_stacks_in_layers(zigzag, dense):
    T = dense["T_w_o"]
    assert len(T) >= 25 and dense["pile"] == "dense"
    thin = zigzag.mesh.extents.min()
    pts = np.einsum("nij,pj->npi", T[:, :3, :3], zigzag.points) + T[:, None, :3, 3]
    assert T[:, 2, 3].max() > 1.5 * thin
    # A quarter of the parts rest on others, not on the floor.
    assert (pts[..., 2].min(axis=1) > 0.5 * thin).mean() > 0.25
    # The drawn walls hold the pile: nothing touches a wall above the rim.
    spec = dense["bin"]
    near = (np.abs(pts[..., 0]) > spec.size_x / 2 - 0.002) | (np.abs(pts[..., 1]) > spec.size_y / 2 - 0.002)
    assert (pts[..., 2][near] <= spec.height).all()
    sparse = render_scene(zigzag, SynthConfig(seed=1, **SMALL), 0, None)["T_w_o"]
    assert T[:, 2, 3].std() > 2 * sparse[:, 2, 3].std()


def test_distractors_occlude_parts_but_are_not_labels(dense):
    assert dense["distractors"] >= 4 and len(dense["T_w_d"]) == dense["distractors"]
    hidden = 0
    for v, arr in enumerate(dense["arrays"]):
        assert len(dense["gt"][str(v)]) == len(dense["T_w_o"])
        assert arr["instance"].max() <= len(dense["T_w_o"])  # no distractor ids among the labels
        assert not (arr["distractors"] & (arr["instance"] > 0)).any()
        for i, info in enumerate(dense["info"][str(v)]):
            full = arr["masks"][i]
            covered = int((full & arr["distractors"]).sum())
            if covered:
                hidden += 1
                assert info["visib_fract"] <= 1.0 - covered / full.sum() + 1e-9
            vis = arr["instance"] == i + 1
            assert not (vis & ~full).any()
            if full.sum():
                assert info["visib_fract"] == pytest.approx(vis.sum() / full.sum())
    assert hidden >= 3


def test_world_cameras_vary_and_their_K_is_the_one_used(zigzag, tmp_path):
    cfg = SynthConfig(randomise="world", scenes=3, parts=(3, 4), distractors=(0, 0), seed=2, image_format="png",
                      **{**SMALL, "views": 1})
    generate_dataset(zigzag, tmp_path / "w", cfg, progress=False)
    Ks, hfovs = [], []
    for s in range(3):
        scene = tmp_path / "w" / f"{s:06d}"
        cam = json.loads((scene / "scene_camera.json").read_text())["0"]
        K = np.array(cam["cam_K"]).reshape(3, 3)
        hfov = np.degrees(2 * np.arctan(0.5 * cfg.width / K[0, 0]))
        assert 40.0 <= hfov <= 72.0 and abs(K[1, 1] / K[0, 0] - 1) <= 0.01
        assert abs(K[0, 2] - (cfg.width - 1) / 2) <= 0.03 * cfg.width
        assert abs(K[1, 2] - (cfg.height - 1) / 2) <= 0.03 * cfg.height
        record = json.loads((scene / "scene_synth.json").read_text())
        assert record["hfov_deg"] == pytest.approx(hfov)
        # A narrower camera stands further away, in proportion to 1 / tan(hfov / 2) (and the tray's size).
        T_c_w = np.eye(4)
        T_c_w[:3, :3] = np.reshape(cam["cam_R_w2c"], (3, 3))
        T_c_w[:3, 3] = np.array(cam["cam_t_w2c"]) / 1000.0
        d = np.linalg.norm(np.linalg.inv(T_c_w)[:3, 3])
        lo, hi = record["distance_range"]
        assert lo - 1e-6 <= d <= hi + 1e-6
        size = np.hypot(record["bin"]["size_x"], record["bin"]["size_y"]) / np.hypot(cfg.bin.size_x, cfg.bin.size_y)
        assert lo == pytest.approx(0.4 * np.tan(np.radians(30)) / np.tan(np.radians(hfov / 2)) * np.clip(size, 0.5, 2))
        # The recorded K projects each part onto its mask.
        gts = json.loads((scene / "scene_gt.json").read_text())["0"]
        infos = json.loads((scene / "scene_gt_info.json").read_text())["0"]
        for gt_id, (g, info) in enumerate(zip(gts, infos, strict=True)):
            if info["px_count_all"] < 30:
                continue
            mask = binary_dilation(np.asarray(Image.open(scene / "mask" / f"000000_{gt_id:06d}.png")) > 0)  # 1 px slack
            R, t = np.reshape(g["cam_R_m2c"], (3, 3)), np.array(g["cam_t_m2c"]) / 1000.0
            uv = np.round(project(K, zigzag.points @ R.T + t)).astype(int)
            inside = (uv[:, 0] >= 0) & (uv[:, 0] < cfg.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cfg.height)
            assert mask[uv[inside, 1], uv[inside, 0]].mean() > 0.98
        Ks.append(K)
        hfovs.append(hfov)
    assert len({round(h, 3) for h in hfovs}) == 3
    assert not np.allclose(Ks[0], Ks[1]) and not np.allclose(Ks[1], Ks[2])
    info = json.loads((tmp_path / "w" / "dataset_info.json").read_text())
    assert info["config"]["K"] is None  # no one K for the dataset


def test_mixed_renderer_and_pile_draw_per_scene_and_leave_the_basic_draws_alone(zigzag):
    tiny = dict(width=64, height=48, views=1, parts=(1, 2), seed=3)
    mixed = [render_scene(zigzag, SynthConfig(renderer="mixed", pile="mixed", **tiny), s, None) for s in range(6)]
    assert {r["renderer"] for r in mixed} == {"gl", "tiny"}
    assert {r["pile"] for r in mixed} == {"sparse", "dense"}
    # A sparse scene of the mixed set is the basic scene of the same seed: the draws of the options
    # come from their own stream.
    s = next(r["scene_id"] for r in mixed if r["pile"] == "sparse")
    plain = render_scene(zigzag, SynthConfig(renderer="gl", **tiny), s, None)
    np.testing.assert_array_equal(plain["T_w_o"], mixed[s]["T_w_o"])


def test_tinted_and_several_lights_reach_both_renderers():
    import trimesh

    rng = np.random.default_rng(0)
    lights = random_lights(rng, np.eye(4))
    assert 1 <= len(lights) <= 3 and all(max(lt.color) == pytest.approx(1.0) for lt in lights)
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    white = Material(albedo=(0.8, 0.8, 0.8), specular=0.0)
    item = [RenderItem("plane", np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1.0]]), 1, white)]
    for backend in ("gl", "tiny"):
        r = make_renderer(backend, 64, 48)
        r.add_mesh("plane", trimesh.creation.box((1.0, 1.0, 0.01)))
        base = Light(position_c=(0.1, -0.2, -0.3), intensity=0.8, ambient=0.1)
        plain = r.render(K, item, light=base).rgb.astype(float)
        warm = r.render(K, item, light=Light((0.1, -0.2, -0.3), 0.8, 0.1, color=(1.0, 0.7, 0.4))).rgb.astype(float)
        assert warm[..., 0].mean() > warm[..., 2].mean() + 15 and abs(plain[..., 0] - plain[..., 2]).max() < 2
        if backend == "gl":  # TinyRenderer shades with the first light only
            two = r.render(K, item, light=[base, Light((0.3, 0.0, -0.3), 0.8, 0.0)]).rgb.astype(float)
            assert two.mean() > plain.mean() + 10
        np.testing.assert_array_equal(r.render(K, item, light=[base]).rgb, plain)
        r.release()


def test_bad_options_are_rejected():
    for kw, word in ((dict(randomise="real"), "randomise"), (dict(pile="heap"), "pile"),
                     (dict(renderer="vulkan"), "renderer"), (dict(distractors=(3, 1)), "distractors"),
                     (dict(hfov_deg=(80.0, 40.0)), "hfov")):
        with pytest.raises(ValueError, match=word):
            SynthConfig(**kw)


def test_cli_flags_reach_the_config(tmp_path):
    import argparse

    from activepose.cli import synth as cli

    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    toml = tmp_path / "s.toml"
    toml.write_text('pile = "dense"\ndistractors = [1, 2]\nhfov_deg = [45.0, 60.0]\n')
    args = p.parse_args(["--out", "x", "--randomise", "world", "--renderer", "mixed", "--config", str(toml)])
    cfg = cli.synth_config(args)
    assert (cfg.randomise, cfg.pile, cfg.renderer, cfg.distractors, cfg.hfov_deg) == \
        ("world", "dense", "mixed", (1, 2), (45.0, 60.0))
    assert cli.synth_config(p.parse_args(["--out", "x", "--config", str(toml), "--pile", "sparse"])).pile == "sparse"
    assert cli.synth_config(p.parse_args(["--out", "x"])).randomise == "basic"


def test_rolled_cameras_keep_positions_and_the_other_draws(zigzag):
    tiny = dict(width=64, height=48, views=3, parts=(2, 3), seed=5, renderer="gl")
    plain = render_scene(zigzag, SynthConfig(**tiny), 0, None)
    rolled = render_scene(zigzag, SynthConfig(roll_deg=180.0, **tiny), 0, None)
    np.testing.assert_array_equal(plain["T_w_o"], rolled["T_w_o"])
    A, B = np.asarray(plain["T_w_c"]), np.asarray(rolled["T_w_c"])
    np.testing.assert_allclose(A[:, :3, 3], B[:, :3, 3])           # the same places
    np.testing.assert_allclose(A[:, :3, 2], B[:, :3, 2], atol=1e-12)  # looking the same way
    roll = np.degrees(np.arccos(np.clip(np.einsum("vi,vi->v", A[:, :3, 0], B[:, :3, 0]), -1, 1)))
    assert roll.max() > 10.0  # about their axes
    with pytest.raises(ValueError, match="roll_deg"):
        SynthConfig(roll_deg=200.0)


def test_aimed_off_centre_cameras_see_the_bin_off_the_image_centre(zigzag):
    tiny = dict(width=64, height=48, views=4, parts=(2, 3), seed=5, renderer="gl")
    plain = render_scene(zigzag, SynthConfig(**tiny), 0, None)
    aimed = render_scene(zigzag, SynthConfig(aim_offset_m=0.1, **tiny), 0, None)
    np.testing.assert_array_equal(plain["T_w_o"], aimed["T_w_o"])
    K = np.asarray(plain["K"]).reshape(3, 3)

    def centre_px(T_w_c):  # where the bin centre is imaged, px from the principal point
        p = np.einsum("vij,j->vi", np.linalg.inv(T_w_c)[:, :3], [0.0, 0.0, 0.0, 1.0])
        return np.linalg.norm(project(K, p) - K[:2, 2], axis=-1)

    assert centre_px(np.asarray(plain["T_w_c"])).max() < 1.0
    assert centre_px(np.asarray(aimed["T_w_c"])).mean() > 3.0
    with pytest.raises(ValueError, match="aim_offset_m"):
        SynthConfig(aim_offset_m=-0.1)
