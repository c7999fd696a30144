"""Renderer speed: ms per 640×480 frame (RGB + depth + instance ids + normals) for 10 parts on a bin,
moderngl/EGL against pybullet's TinyRenderer, measured in the same run.

    python benchmarks/bench_render.py [--repeats 20]

Writes benchmarks/results/render.md. Not run by CI.

``python benchmarks/run.py render`` runs it with the arguments of ``benchmarks/manifests/render.toml``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from activepose.geometry.viewpoints import candidate_views
from activepose.objects import builtin_part
from activepose.render import Material, RenderItem, make_renderer
from activepose.synth import BinSpec, bin_mesh, default_K, drop_parts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "render.md"))
    args = ap.parse_args()
    rows = ["# Renderer speed, 640×480, 10 parts + bin", "",
            f"`python benchmarks/bench_render.py --repeats {args.repeats}` (median ms per frame)", "",
            "| part (faces) | gl opaque | gl transparent (2 passes) | gl full masks (10) | tiny | tiny / gl |",
            "|---|---|---|---|---|---|"]
    K = default_K(640, 480)
    T_c_w = np.linalg.inv(candidate_views(55)[0])
    for name in ("zigzag", "gear", "eye_bolt"):
        model = builtin_part(name)
        T_w_o = drop_parts(model.mesh, 10, BinSpec(), seed=0)
        res = {}
        for backend in ("gl", "tiny"):
            r = make_renderer(backend, 640, 480, near=0.05, far=3.0)
            r.add_mesh("part", model.mesh)
            r.add_mesh("bin", bin_mesh(BinSpec()))
            bin_item = RenderItem("bin", T_c_w, 99, Material(noise=0.4))
            for mat_name, mat in (("opaque", Material()), ("transparent", Material(transparency=0.8))):
                if backend == "tiny" and mat_name == "transparent":
                    continue
                items = [RenderItem("part", T_c_w @ T, i + 1, mat) for i, T in enumerate(T_w_o)] + [bin_item]
                r.render(K, items)
                ts = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    r.render(K, items)
                    ts.append(time.perf_counter() - t0)
                res[(backend, mat_name)] = 1000 * float(np.median(ts))
            if backend == "gl":
                ts = []
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    r.render_masks(K, items[:-1])
                    ts.append(time.perf_counter() - t0)
                res[("gl", "masks")] = 1000 * float(np.median(ts))
            r.release()
        rows.append(f"| {name} ({len(model.mesh.faces)}) | {res[('gl', 'opaque')]:.1f} | "
                    f"{res[('gl', 'transparent')]:.1f} | {res[('gl', 'masks')]:.1f} | {res[('tiny', 'opaque')]:.1f} | "
                    f"{res[('tiny', 'opaque')] / res[('gl', 'opaque')]:.1f}× |")
    text = "\n".join(rows) + "\n"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text)
    tmp.replace(out)
    print(text)


if __name__ == "__main__":
    main()
