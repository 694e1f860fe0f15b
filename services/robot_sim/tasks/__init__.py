"""Simulated manipulation tasks, looked up by name."""

from __future__ import annotations

from services.robot_sim.tasks.base import Task

TASK_NAMES = ("pick_place", "cup_transfer", "peg_insertion", "box_organizing")


def make_task(name: str, **kwargs) -> Task:
    """Instantiate the task ``name`` (see ``TASK_NAMES``)."""
    if name == "pick_place":
        from services.robot_sim.tasks.pick_place import PickPlace as cls
    elif name == "cup_transfer":
        from services.robot_sim.tasks.cup_transfer import CupTransfer as cls
    elif name == "peg_insertion":
        from services.robot_sim.tasks.peg_insertion import PegInsertion as cls
    elif name == "box_organizing":
        from services.robot_sim.tasks.box_organizing import BoxOrganizing as cls
    else:
        raise ValueError(f"task_name: unknown task {name!r} (known: {', '.join(TASK_NAMES)})")
    return cls(**kwargs)
