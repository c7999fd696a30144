"""``Match``: one orientation hypothesis of a template bank, unpacking as ``(R_c_o, score)``."""

from __future__ import annotations

import numpy as np

from ..geometry import so3

__all__ = ["Match"]


class Match(tuple):
    """One hypothesis. Unpacks as ``(R_c_o, score)`` (DESIGN §5); more in attributes.

    Attributes:
        R_c_o: ``(3, 3)`` object-to-camera rotation.
        score: LINE-2D similarity in ``[0, 1]``.
        offset: ``(2,)`` (dx, dy) shift of the template that matched, in RoI pixels (the object's
            projected centre lies that far from the RoI centre); :func:`estimate_orientation`
            converts it to image pixels in ``offset_px``.
        template: index of the template in its bank.
    """

    R_c_o: np.ndarray
    score: float

    def __new__(cls, R_c_o: np.ndarray, score: float, offset=(0, 0), template: int = -1, **extra):
        self = super().__new__(cls, (R_c_o, float(score)))
        self.R_c_o = R_c_o
        self.score = float(score)
        self.offset = np.asarray(offset, dtype=float)
        self.template = int(template)
        for k, v in extra.items():
            setattr(self, k, v)
        return self

    def __repr__(self) -> str:
        ang = np.degrees(np.linalg.norm(so3.log(self.R_c_o)))
        return (f"Match(score={self.score:.3f}, template={self.template}, rotation={ang:.1f}°, "
                f"offset=({self.offset[0]:.1f}, {self.offset[1]:.1f}))")
