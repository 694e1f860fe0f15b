import pytest

from services.robot_sim.sim import SimRobot
from services.robot_sim.tasks import TASK_NAMES


@pytest.fixture(scope="module")
def sims():
    """One simulator per task, shared by a test module (building the MJCF costs ~0.3 s each)."""
    out = {t: SimRobot(t, seed=0) for t in TASK_NAMES}
    yield out
    for s in out.values():
        s.close()
