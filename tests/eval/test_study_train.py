"""``lago study train``: per-task recipes, their data, and trainings run side by side."""

from __future__ import annotations

import json

import pytest

from lago.eval.experiments import cli
from lago.eval.experiments.recipes import RECIPES, Recipe, recipe
from lago.eval.experiments.studies import TASKS


def test_every_task_has_a_recipe_and_its_data_is_named_by_it(tmp_path):
    assert set(RECIPES) == set(TASKS)
    assert recipe("pick_place").data_dir(tmp_path) == tmp_path / "data" / "pick_place_dart030"
    peg = recipe("peg_insertion")
    assert peg.data_dir(tmp_path).name == "peg_insertion_dart030_n1000"
    assert peg.data_dir(tmp_path, "keyboard").name == "peg_insertion_keyboard_dart030_n1000"
    assert Recipe("pick_place", steps=10, perturb=0.0).data_dir(tmp_path).name == "pick_place"
    with pytest.raises(ValueError, match="no recipe"):
        recipe("stack_blocks")
    with pytest.raises(ValueError, match="steps"):
        Recipe("pick_place", steps=0)
    # overrides replace fields; None keeps the recipe's
    r = peg.with_overrides(steps=5, lr=None)
    assert (r.steps, r.lr, r.action_frame) == (5, peg.lr, "ee")


def test_data_of_another_recipe_is_named_not_used():
    r = recipe("peg_insertion")
    attrs = {"task": "peg_insertion", "expert": "scripted", "seed": r.seed, "perturb": r.perturb}
    assert r.data_mismatch(attrs, r.episodes) == []
    bad = r.data_mismatch({**attrs, "seed": 0}, 200)
    assert len(bad) == 2 and "seed" in bad[0] and "200 episodes" in bad[1]
    # a collection with a knob the recipe leaves off (fine noise, misses, cameras, a dwell) is other data
    for extra in (
        {"perturb_fine": 0.003},
        {"insert_miss": 0.5},
        {"cameras": ["ext0"]},
        {"obstacles": True},
        {"dwell": 4},
    ):
        bad = r.data_mismatch({**attrs, **extra}, r.episodes)
        assert len(bad) == 1 and bad[0].startswith(next(iter(extra))), (extra, bad)


def test_train_all_collects_and_trains_side_by_side_then_skips(tmp_path):
    """Two variants on one recipe's data, in two spawned processes; a rerun trains nothing."""
    over = {"steps": 2, "batch": 4, "episodes": 2}
    wanted = [("pick_place", "dp", "scripted"), ("pick_place", "la_cfg", "scripted")]
    ck = tmp_path / "checkpoints"
    records = cli.train_all(wanted, over, "cpu", 1, ck, workers=2, fp16=True, root=tmp_path)
    jobs = {r["job"]: r for r in records}
    assert set(jobs) == {"collect pick_place_dart030_n2", "train pick_place_dp", "train pick_place_la_cfg"}
    assert jobs["collect pick_place_dart030_n2"]["episodes"] == 2
    for v in ("dp", "la_cfg"):
        assert jobs[f"train pick_place_{v}"]["steps"] == 2
        cfg = json.loads((ck / "studies" / f"pick_place_{v}" / "config.json").read_text())
        assert cfg["weights_dtype"] == "float16"
        assert cfg["model"]["variant"] == v
        assert cfg["model"]["obs_features"] == recipe("pick_place").obs_features
    assert cli.train_all(wanted, over, "cpu", 1, ck, workers=2, root=tmp_path) == []
    # a dataset of that name collected another way is refused, not trained on
    import zarr

    g = zarr.open_group(str(tmp_path / "data" / "pick_place_dart030_n2"), mode="r+")
    g.attrs["seed"] = 7
    with pytest.raises(ValueError, match="other demonstrations.*seed 7"):
        cli.train_all(wanted, over, "cpu", 1, ck, root=tmp_path)
