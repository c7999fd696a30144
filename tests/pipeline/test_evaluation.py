"""evaluate_dataset's active comparison: what the Random policy draws."""

from activepose.data import list_scenes


def test_random_policy_draws_anew_in_every_scene_and_reproducibly(bin_dataset):
    """Synthetic bins share one candidate layout: one seed for every scene made "Random" the same views in
    every bin. Each scene (here the same one listed twice) gets its own draws; a rerun gets the same."""
    from activepose.objects import builtin_part
    from activepose.pipeline import EvaluationConfig, evaluate_dataset

    model = builtin_part("zigzag")
    path = list_scenes(bin_dataset)[0]
    cfg = EvaluationConfig(view_counts=(), policies=("random",), init_views=2, max_views=5, seeds=2,
                           measurements="simulated")

    def views():
        res = evaluate_dataset(bin_dataset, model, cfg, scenes=[path, path], progress=False)
        return [(r.mode, r.views) for r in res.records]

    got = views()
    assert [m for m, _ in got] == ["random#0", "random#1"] * 2
    assert all(v[:2] == (0, 1) and len(set(v)) == 5 for _, v in got)
    assert [v for _, v in got[:2]] != [v for _, v in got[2:]]  # the second scene draws other views
    assert views() == got
