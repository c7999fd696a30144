"""The pose refiner's inputs across ``objects()`` calls: each detection's maps come with the same scratch dict
(:class:`~activepose.estimate.alignment.RefinerView`) for the first refinement, the rescue's starts and later calls;
a call with no new view refines nothing, the rescue included."""

import dataclasses

import numpy as np

from activepose.estimate import SIMULATED_SCENE, AssociationConfig, EdgeMaps, NoiseModel, SceneEstimator, simulate_views
from activepose.estimate.alignment import RefinerView
from activepose.geometry import camera, se3, so3, viewpoints
from activepose.objects import builtin_part

K0 = camera.intrinsics(554.3, 554.3, 319.5, 239.5)
BIN = ((-0.18, -0.14, -0.02), (0.18, 0.14, 0.12))


@dataclasses.dataclass
class Maps:
    """A measurer whose edge map of detection ``d`` in view ``v`` reads ``100 v + d`` (no orientations)."""

    view: int

    def orient(self, detection, t_c_o, cov_t_c):
        return None

    def maps(self, detection):
        return EdgeMaps(np.full((480, 640), 100 * self.view + detection, np.float32))

    def probe(self, u, radius_px):
        return None


def test_each_detection_keeps_its_scratch_and_nothing_is_refined_twice():
    model = builtin_part("zigzag")
    rng = np.random.default_rng(11)
    g = np.stack(np.meshgrid([-0.06, 0.0, 0.06], [-0.03, 0.03]), -1).reshape(-1, 2)
    T_w_o = se3.make_T(so3.random_rotation(rng, 6), np.c_[g, np.full(6, 0.01)])
    T_w_q = T_w_o.copy()
    T_w_q[0, :3, 3] += [0.02, 0.0, 0.0]  # part 0's centres 20 mm off: its first refinement fits badly
    T_w_c = viewpoints.candidate_views(55, seed=9)[::9]
    sims = simulate_views(T_w_q, T_w_c, K0, NoiseModel.constant(0.3, 1.0, 0.0), 5, None, model.symmetries)
    calls, scratch = [], {}

    def refiner(hyps, t_w_o, views):
        calls.append(t_w_o.copy())
        for v in views:
            assert isinstance(v, RefinerView) and len(v) == 3
            key = int(v[0][0, 0])
            assert scratch.setdefault(key, v.scratch) is v.scratch  # the same dict, call after call
            v.scratch["seen"] = v.scratch.get("seen", 0) + 1
        d = np.linalg.norm(T_w_o[:, :3, 3] - t_w_o, axis=1)
        i = int(np.argmin(d))
        if d[i] < 0.010:  # a start near a part finds it, a good fit
            return T_w_o[i, :3, :3], T_w_o[i, :3, 3], 0.5
        return hyps[0], t_w_o, 1.5

    cfg = dataclasses.replace(SIMULATED_SCENE, association=AssociationConfig(workspace=BIN),
                              rescue=dataclasses.replace(SIMULATED_SCENE.rescue, fit_ratio=1.1))
    est = SceneEstimator(model, cfg, pose_refiner=refiner)
    for v, s in enumerate(sims[:-1]):
        est.add_view(s.measurements, T_w_c[v], K0, Maps(v))
    first = est.objects()
    assert len(calls) > 6 and [o.alignment_cost for o in first] == [0.5] * 6  # part 0 was rescued
    assert len({id(d) for d in scratch.values()}) == len(scratch) >= 6 * 3
    assert max(d["seen"] for d in scratch.values()) > 1  # the rescue's starts were given the same scratch
    n = len(calls)
    again = est.objects()
    assert len(calls) == n  # nothing changed: neither the alignment nor the rescue ran
    assert all(np.array_equal(a.T_w_o, b.T_w_o) for a, b in zip(first, again, strict=True))
    before = dict(scratch)
    est.add_view(sims[-1].measurements, T_w_c[len(sims) - 1], K0, Maps(len(sims) - 1))
    est.objects()
    assert len(calls) > n and all(scratch[k] is d for k, d in before.items())
