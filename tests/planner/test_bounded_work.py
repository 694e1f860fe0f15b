"""Bounded work per message in the planner: hostile scenes and chunks are answered or refused
within a time and memory bound (docs/ARCHITECTURE.md, "Work caps"), and each refusal is counted.

Messages are built with ``model_construct`` (no validation), so the service is tested against
what any decoder might let through, not only what ``common.messages`` accepts today.
"""

from __future__ import annotations


import numpy as np
import pytest

from common.config import StackConfig
from common.messages import ArmPart as ArmPartMsg
from common.messages import Obstacle as ObstacleMsg
from common.messages import PolicyChunk
from common.messages import Scene as SceneMsg
from services.planner.collision import Scene, SceneParams, WorkCapExceeded
from services.planner.ego import EgoParams, plan
from services.planner.local_filter import local_filter
from services.planner.server import PlannerParams, PlannerService, algorithm_params
from services.planner.trigger import GoalTrigger
from tests.conftest import bounded as _bounded

#: CPU seconds of the calling thread (other processes' load does not count; tracemalloc's
#: overhead does): generous, the point is "not hours". Refusals take milliseconds
TIME_S = 2.0
WORK_S = 5.0  # a case that plans or solves
PEAK_MB = 200.0
LO, HI = (0.25, -0.45, 0.02), (0.8, 0.45, 0.6)
WALL = [{"kind": "box", "pos": [0.5, 0.0, 0.15], "quat": [1, 0, 0, 0], "size": [0.03, 0.1, 0.15]}]


def bounded(fn, *args, seconds: float = TIME_S, **kw):
    return _bounded(fn, *args, seconds=seconds, peak_mb=PEAK_MB, **kw)


def scene_msg(obstacles, lo=LO, hi=HI, scene_id=2) -> SceneMsg:
    obs = [
        ObstacleMsg.model_construct(
            kind=o["kind"],
            pos=np.asarray(o["pos"], float),
            quat=np.asarray(o["quat"], float),
            size=np.asarray(o["size"], float),
        )
        for o in obstacles
    ]
    return SceneMsg.model_construct(
        scene_id=scene_id, obstacles=obs, workspace_lo=np.asarray(lo, float), workspace_hi=np.asarray(hi, float)
    )


def chunk_msg(actions=None, goal=(0.7, 0.0, 0.15), pva=None) -> PolicyChunk:
    if actions is None:
        actions = np.zeros((16, 10))
        actions[:, 0] = np.linspace(0.35, 0.65, 16)
        actions[:, 2] = 0.15
        actions[:, 3] = actions[:, 7] = actions[:, 9] = 1.0
    kw = {} if pva is None else {"effect_step": 0, "effect_pva": np.asarray(pva, float)}
    return PolicyChunk.model_construct(
        request_id=1,
        episode=0,
        obs_step=0,
        actions=np.asarray(actions, np.float32),
        goal=np.asarray(goal, np.float32),
        variant="v",
        model_id="m",
        inference_ms=1.0,
        **kw,
    )


def service(mode: str = "goal") -> PlannerService:
    svc = PlannerService(StackConfig(), {"mode": mode})
    assert svc.receive_scene(scene_msg(WALL, scene_id=1))
    return svc


def pva(p, v=0.0, a=0.0) -> np.ndarray:
    out = np.zeros((3, 10))
    out[0, :3], out[1, :3], out[2, :3] = p, v, a
    out[0, 3] = out[0, 7] = out[0, 9] = 1.0
    return out


BIG = [{"kind": "box", "pos": [0.5, 0.0, 0.3], "quat": [1, 0, 0, 0], "size": [10.0, 10.0, 10.0]}] * 64


# ---------------------------------------------------------------------------- the caps' sizes
def test_the_shipped_workspace_fits_the_grid_cap_with_margin():
    algo = algorithm_params(StackConfig(), PlannerParams())
    sp = algo.scene
    assert sp.grid_cells == 28 * 46 * 30  # 0.55 x 0.9 x 0.58 m at 0.02 m
    assert sp.grid_cells * 10 < sp.max_grid_cells
    # the same workspace at half the resolution still fits
    assert SceneParams(resolution=0.01).grid_cells < sp.max_grid_cells
    # 64 obstacles of 10 cm (the wire's obstacle count) fit the build cap
    rng = np.random.default_rng(0)
    obs = [
        {"kind": "box", "pos": rng.uniform(LO, HI), "quat": [1, 0, 0, 0], "size": [0.05, 0.05, 0.05]} for _ in range(64)
    ]
    assert bounded(Scene, obs, sp, seconds=WORK_S).grid is not None


# ---------------------------------------------------------------------------- hostile scenes
def test_a_workspace_of_1000_m_is_refused_before_allocating():
    exc = bounded(Scene, WALL, SceneParams(lo=(-1000.0,) * 3, hi=(1000.0,) * 3))
    assert isinstance(exc, WorkCapExceeded) and exc.cap == "grid_cells" and exc.need > 1e14


def test_the_service_keeps_its_scene_and_counts_a_refused_one():
    svc = service()
    before = (svc.scene, svc.filter_scene, svc.scene_id)
    assert bounded(svc.receive_scene, scene_msg(WALL, lo=(-1000.0,) * 3, hi=(1000.0,) * 3)) is False
    assert (svc.scene, svc.filter_scene, svc.scene_id) == before
    assert svc.counters.get("rejected_scenes") == 1 and svc.counters.get("work_cap_grid_cells") == 1
    assert bounded(svc.receive_scene, scene_msg(BIG, scene_id=3)) is False
    assert svc.counters.get("work_cap_grid_evals") == 1 and svc.scene is before[0]
    # the kept scene still plans
    msg, failed = bounded(svc.process, chunk_msg(), None, seconds=WORK_S)
    assert msg.source == "planner" and not failed


def test_a_scene_beyond_a_cap_only_with_its_arm_keeps_its_obstacles():
    # 64 obstacles x the arm's covering spheres exceed the copy cap; the obstacles alone do not
    svc = service()
    rng = np.random.default_rng(3)
    obs = [
        {"kind": "sphere", "pos": rng.uniform(LO, HI), "quat": [1, 0, 0, 0], "size": [0.02, 0.0, 0.0]}
        for _ in range(64)
    ]
    msg = scene_msg(obs, scene_id=5)
    arm = [
        ArmPartMsg.model_construct(
            name=f"link{i}", a=np.array([0.0, 0.0, 0.05 * i]), b=np.array([-0.1, 0.0, 0.05 * i + 0.2]), radius=0.05
        )
        for i in range(6)
    ]
    msg = SceneMsg.model_construct(**{**dict(msg), "arm": arm})
    with pytest.raises(WorkCapExceeded):
        Scene([o for o in obs], svc.scene_params, arm=arm)
    assert bounded(svc.receive_scene, msg, seconds=WORK_S) is True
    assert svc.scene_id == 5 and len(svc.scene) == 64 and svc.scene.arm_offsets.shape == (1, 3)  # the hand only
    assert svc.counters.get("scene_arm_dropped") == 1 and svc.counters.get("work_cap_obstacle_copies") == 1
    assert svc.counters.get("rejected_scenes") == 0
    # a scene beyond a cap without any arm is still refused whole
    assert bounded(svc.receive_scene, scene_msg(BIG, scene_id=6)) is False and svc.scene_id == 5


def test_obstacles_at_the_size_bound_x64_are_refused():
    exc = bounded(Scene, BIG)
    assert isinstance(exc, WorkCapExceeded) and exc.cap == "grid_evals"
    exc = bounded(Scene, BIG[:1] * 65, build_grid=False)
    assert isinstance(exc, WorkCapExceeded) and exc.cap == "obstacles"
    # a few of them fit (each covers the whole grid) and give a blocked grid, not a crash
    sc = bounded(Scene, BIG[:4])
    assert sc.grid.occupied.all()
    r = bounded(plan, [0.4, 0.0, 0.3], [0.7, 0.0, 0.3], sc)
    assert not r.success and r.reason in ("goal_blocked", "start_in_collision")


def test_a_grid_is_built_only_where_obstacles_reach():
    # an obstacle far outside the workspace costs nothing; the grid is the same as without it
    far = [{"kind": "sphere", "pos": [900.0, 900.0, 900.0], "quat": [1, 0, 0, 0], "size": [5.0]}]
    a = bounded(Scene, WALL + far * 64, SceneParams(max_obstacles=65))
    assert np.array_equal(a.grid.occupied, Scene(WALL).grid.occupied)


# ---------------------------------------------------------------------------- sampling caps
def test_a_clearance_check_over_a_km_is_refused_and_free_space_costs_nothing():
    sc = Scene(WALL)
    exc = bounded(sc.polyline_clearance, np.array([[0.3, 0.0, 0.1], [1e3, 1e3, 1e3]]))
    assert isinstance(exc, WorkCapExceeded) and exc.cap == "check_samples"
    assert np.all(bounded(Scene([]).polyline_clearance, np.array([[0.0, 0, 0], [1e3, 1e3, 1e3]])) == np.inf)
    # each segment is sampled by its own length: a long one does not oversample the others
    pts = np.array([[0.3, 0.0, 0.1], [0.3, 0.0, 0.11], [0.3 + 300.0 * 0.005, 0.0, 0.11]])
    d = sc.polyline_clearance(pts, 0.005)
    assert d.shape == (2,) and np.all(np.isfinite(d))


@pytest.mark.parametrize("p", [1e3, 10.0, -10.0])
def test_a_start_far_outside_the_workspace(p):
    sc = Scene(WALL)
    start = np.array([p, -p, p])
    r = bounded(plan, start, [0.7, 0.0, 0.15], sc, start_v=np.full(3, p), start_a=np.full(3, p))
    assert not r.success and r.reason == "workspace"
    out = bounded(GoalTrigger().step, 0.0, start, np.array([0.7, 0.0, 0.15]), sc, chunk_msg().actions.astype(float))
    assert out.flagged and out.plan_reason == "workspace"
    # the local filter checks the segment from there: refused past the sample cap, else checked
    res = bounded(local_filter, chunk_msg().actions.astype(float), start, sc, seconds=WORK_S)
    if abs(p) >= 1e3:
        assert isinstance(res, WorkCapExceeded) and res.cap == "check_samples"
    else:
        assert not isinstance(res, Exception) and res.chunk.shape == (16, 10)


def test_the_plan_cpu_budget_ends_a_plan_as_a_flagged_result():
    r = bounded(plan, [0.35, 0.0, 0.15], [0.7, 0.0, 0.15], Scene(WALL), params=EgoParams(max_plan_cpu_s=1e-4))
    assert not r.success and r.reason == "work_cap" and r.info["work_cap"] == "plan_cpu"
    with pytest.raises(ValueError):
        EgoParams(max_plan_cpu_s=0.0)


def test_astar_and_the_optimizer_are_bounded_by_their_params():
    prm = EgoParams()
    assert prm.astar.max_expansions <= 20_000 and prm.lbfgs_maxiter * prm.max_rounds <= 2_000
    r = bounded(plan, [0.35, 0.0, 0.15], [0.7, 0.0, 0.15], Scene(WALL), seconds=WORK_S)
    assert r.info.get("astar_expansions", 0) <= prm.astar.max_expansions * max(1, r.info.get("astar_calls", 1))
    assert all(nit <= prm.lbfgs_maxiter for nit, _, _ in r.info.get("lbfgs", []))
    assert r.rounds <= prm.max_rounds


# ---------------------------------------------------------------------------- the service
@pytest.mark.parametrize("mode", ["local", "goal", "none"])
@pytest.mark.parametrize("case", ["pva10", "pva-10", "far_start", "goal_10m", "spread_actions"])
def test_the_service_answers_hostile_chunks_in_bounded_work(mode, case):
    svc = service(mode)
    actions = None
    kw: dict = {}
    if case == "pva10":
        kw["pva"] = np.full((3, 10), 10.0)
    elif case == "pva-10":
        kw["pva"] = np.full((3, 10), -10.0)
    elif case == "far_start":
        kw["pva"] = pva([-10.0, 10.0, -10.0])
    elif case == "goal_10m":
        kw["goal"] = (10.0, 10.0, 10.0)
    else:  # actions jumping across the wire's position bound every step
        actions = np.zeros((16, 10))
        actions[:, :3] = np.where(np.arange(16)[:, None] % 2 == 0, -10.0, 10.0)
        actions[:, 3] = actions[:, 7] = 1.0
    msg, failed = bounded(svc.process, chunk_msg(actions, **kw), None, seconds=WORK_S)
    assert msg.actions.shape == (16, 10) and np.all(np.isfinite(msg.actions))
    caps = {k: v for k, v in svc.counters.snapshot().items() if k.startswith("work_cap_")}
    if case == "spread_actions" and mode != "none":
        # 16 segments of 35 m at 5 mm: beyond the sample cap, passed through flagged and counted
        assert failed and msg.source == "policy" and "work_cap" in msg.trigger
        assert caps == {"work_cap_check_samples": 1}
        np.testing.assert_array_equal(msg.actions, chunk_msg(actions).actions)
    if case in ("pva10", "pva-10", "far_start") and mode == "goal":
        assert failed and "workspace" in msg.trigger  # a start outside the workspace cannot be planned from
    if failed and "work_cap" in msg.trigger:
        assert sum(caps.values()) == 1


def test_a_chunk_beyond_the_plan_budget_is_passed_through_flagged_and_counted():
    svc = service("goal")
    svc.trigger.ego_params = EgoParams(max_plan_cpu_s=1e-4)
    msg, failed = bounded(svc.process, chunk_msg(), None)
    assert failed and msg.plan_failed and "work_cap plan_cpu" in msg.trigger
    assert svc.counters.get("work_cap_plan_cpu") == 1


def test_the_plan_wall_budget_ends_a_plan_as_a_flagged_result():
    r = bounded(plan, [0.35, 0.0, 0.15], [0.7, 0.0, 0.15], Scene(WALL), params=EgoParams(max_plan_wall_s=1e-5))
    assert not r.success and r.reason == "work_cap" and r.info["work_cap"] == "plan_wall"
    with pytest.raises(ValueError):
        EgoParams(max_plan_wall_s=float("inf"))


def test_a_realtime_chunk_plans_within_what_its_time_budget_leaves():
    svc = PlannerService(StackConfig(), {"mode": "goal", "budget_reserve_ms": 250.0, "min_plan_ms": 30.0})
    c = chunk_msg()
    assert svc.plan_budget_s(c) is None  # the stepped clock sends no budget: no wall-clock cap
    c = c.model_copy(update={"inference_ms": 150.0, "budget_ms": 700.0})
    assert svc.plan_budget_s(c) == pytest.approx(0.3)
    assert svc.plan_budget_s(c, spent_s=0.1) == pytest.approx(0.2)
    c = c.model_copy(update={"budget_ms": 100.0})  # inference used it all: still the floor
    assert svc.plan_budget_s(c) == pytest.approx(0.03)


def test_a_plan_over_the_chunks_time_budget_passes_the_policy_through_flagged_and_counted():
    # the same chunk: planned around the wall without a budget; with one it cannot meet, the
    # policy's chunk goes on (through the local filter) and the overrun is counted
    free = service("goal")
    msg, failed = bounded(free.process, chunk_msg(), None, seconds=WORK_S)
    assert not failed and msg.source == "planner"
    svc = PlannerService(StackConfig(), {"mode": "goal", "budget_reserve_ms": 0.0, "min_plan_ms": 1e-3})
    assert svc.receive_scene(scene_msg(WALL, scene_id=1))
    c = chunk_msg().model_copy(update={"budget_ms": 1.0})  # what inference (1 ms) left: nothing
    msg, failed = bounded(svc.process, c, None)
    assert failed and msg.plan_failed and "work_cap plan_wall" in msg.trigger and msg.source != "planner"
    assert svc.counters.get("work_cap_plan_wall") == 1
