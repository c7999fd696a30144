"""Regenerate the pictures in docs/img: every built-in part (matte, metal, transparent, edge map)
and one synthetic bin view per material (RGB beside the parts' edge maps).

    python docs/make_pictures.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from activepose.objects import BUILTIN_PARTS, builtin_part
from activepose.render.preview import preview_image
from activepose.synth import SynthConfig, render_scene

OUT = Path(__file__).parent / "img"


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for name in BUILTIN_PARTS:
        Image.fromarray(preview_image(builtin_part(name), size=200)).save(OUT / f"part_{name}.png")
    model = builtin_part("zigzag")
    for material in ("matte", "metal", "transparent"):
        cfg = SynthConfig(views=1, parts=(18, 18), material=material, seed=1)
        a = render_scene(model, cfg, 0, None)["arrays"][0]
        edges = np.repeat((a["edges"] * 255).astype(np.uint8)[..., None], 3, axis=2)
        img = np.hstack([a["rgb"], edges])
        Image.fromarray(img).resize((img.shape[1] // 2, img.shape[0] // 2), Image.LANCZOS).save(
            OUT / f"bin_{material}.png")


if __name__ == "__main__":
    main()
