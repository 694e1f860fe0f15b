"""Per-task recipes: how the studies' checkpoints are trained, in one place.

A recipe names a task's demonstrations (how many, their noise, the first seed) and its training
run (steps, batch, learning rate, observation features, action frame). Every variant of a task
uses its task's recipe, so a comparison gives each variant the same data and budget. Fields not
named here are :class:`~services.inference.train.TrainConfig`'s defaults. Each recipe is the
best one measured for its task on this machine; ``section`` is where ``reports/training.md``
measured it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

from services.robot_sim.collect import PERTURB_SUGGESTED

DEMOS = 200  # demonstrations a recipe keeps unless it says otherwise (not in the data's name)
#: what a recipe's collection leaves off: a dataset recorded with any of these is other data
PLAIN_COLLECTION = {
    "perturb_fine": 0.0,
    "insert_miss": 0.0,
    "clean_frac": 0.0,
    "obstacles": False,
    "cameras": [],
    "dwell": 0,
}


@dataclass(frozen=True)
class Recipe:
    task: str
    steps: int
    episodes: int = DEMOS  # demonstrations kept
    perturb: float = PERTURB_SUGGESTED  # DART-style position noise of the demonstrations (m)
    seed: int = 0  # seed of the first collection attempt
    batch: int = 256
    lr: float = 5e-4
    norm: str = "rot_identity"
    obs_features: str = "relative"
    action_frame: str = "world"
    section: str = ""

    def __post_init__(self) -> None:
        for name in ("steps", "episodes", "batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"recipe {self.task}: {name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise ValueError(f"recipe {self.task}: lr must be > 0, got {self.lr}")
        if not self.perturb >= 0:
            raise ValueError(f"recipe {self.task}: perturb must be >= 0, got {self.perturb}")

    def data_dir(self, root: Path, demos: str = "scripted") -> Path:
        """Where its demonstrations live (``data/<task>[_<demos>]_dart030[_n1000]``)."""
        style = "" if demos == "scripted" else f"_{demos}"
        noise = f"_dart{round(self.perturb * 1000):03d}" if self.perturb > 0 else ""
        count = f"_n{self.episodes}" if self.episodes != DEMOS else ""
        return root / "data" / f"{self.task}{style}{noise}{count}"

    def data_mismatch(self, attrs: dict, n_episodes: int, demos: str = "scripted") -> list[str]:
        """How a collected dataset (its attributes and episode count) differs from this recipe's
        demonstrations; empty when it is them. Training on other data would be a different
        comparison than the report states."""
        want = {"task": self.task, "expert": demos, "seed": self.seed, "perturb": self.perturb, **PLAIN_COLLECTION}
        bad = [f"{k} {attrs.get(k, v)!r} (recipe: {v!r})" for k, v in want.items() if attrs.get(k, v) != v]
        if n_episodes != self.episodes:
            bad.append(f"{n_episodes} episodes (recipe: {self.episodes})")
        return bad

    def with_overrides(self, **kw) -> Recipe:
        """The recipe with the given fields replaced (``None`` values are ignored)."""
        return replace(self, **{k: v for k, v in kw.items() if v is not None})


RECIPES: dict[str, Recipe] = {
    "pick_place": Recipe("pick_place", steps=6000, section="10, 14"),
    "cup_transfer": Recipe("cup_transfer", steps=9000, section="11, 12"),
    "box_organizing": Recipe("box_organizing", steps=12000, section="13, 16"),
    # the peg needs millimetres: five times the demonstrations, the pairwise differences and
    # actions relative to the hand (sections 15 and 19). The hand frame is dp's and the
    # regressor's best; la_cfg does better in the world frame in process (10 against 1 of 50)
    # and the same in the stack (12 of 50), section 20. 3000 demonstrations in the world frame
    # are worse for both at this budget (dp 13, la_cfg 3 of 50), section 21
    "peg_insertion": Recipe(
        "peg_insertion",
        steps=6000,
        episodes=1000,
        seed=500000,
        obs_features="pairwise",
        action_frame="ee",
        section="15, 19",
    ),
}


def recipe(task: str) -> Recipe:
    if task not in RECIPES:
        raise ValueError(f"no recipe for task {task!r}; known: {sorted(RECIPES)}")
    return RECIPES[task]
