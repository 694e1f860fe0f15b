"""Each default is written once (common/config.py's docstring says where each kind lives).

Two checks: a source scan that fails on a second literal default for the same parameter name,
and the behaviour it protects: an algorithm object built with its own defaults (as a benchmark,
a test or a notebook builds it) is the one the shipped stack runs.
"""

from __future__ import annotations

import ast
import dataclasses
from collections import defaultdict
from pathlib import Path

import pytest

from common.config import DEFAULT_LIMITS, DEFAULT_TIMING, LimitsConfig, StackConfig, TimingConfig, load_config
from common.exec_config import ExecutorConfig

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "services", "lago")

#: names that several classes define with literal defaults of their own, because they mean
#: different things there: name -> (the classes allowed, why)
OWN_MEANING = {
    "seed": (
        {"RobotSimParams", "TrainConfig", "RegressorConfig", "EvalSpec", "Recipe"},
        "each seeds its own generator: episodes from 0, training, held-out rollouts from 1000, "
        "a recipe's first demonstration",
    ),
    "episodes": (
        {"RobotSimParams", "EvalSpec", "StudySettings", "Recipe"},
        "a service run (1), a quick eval (10), a study point (50), a recipe's demonstrations (200)",
    ),
    "steps": ({"TrainConfig", "RegressorConfig"}, "the diffusion policy's and the regressor's budgets"),
    "batch": (
        {"TrainConfig", "RegressorConfig", "Recipe"},
        "the diffusion policy's and the regressor's batches, and the one the study recipes share",
    ),
    "lr": (
        {"TrainConfig", "RegressorConfig", "Recipe"},
        "the diffusion policy's and the regressor's rates, and the one the study recipes share",
    ),
    "delay": ({"RobotSimParams", "EvalSpec", "StudySettings"}, "0 = none for a run; the studies' δ = 3 is the paper's"),
    "shift": ({"RobotSimParams", "EvalSpec"}, "0 = no forced shift"),
    "check_step": ({"EgoParams", "TriggerParams"}, "the plan's fine check and the kept plan's re-check"),
    "limit_margin": ({"ArmConfig", "EgoParams"}, "joint-range margin (rad) and a fraction of v/a limits"),
    "rt_priority": (
        {"ExecutorConfig", "RobotSimParams"},
        "the executor as a library runs without realtime priority; robot_sim's loop asks for 10",
    ),
    "v_max": ({"LimitsConfig", "ExpertConfig"}, "the expert plans below the executor's limit"),
    "a_max": ({"LimitsConfig", "ExpertConfig"}, "the expert plans below the executor's limit"),
}

#: the stack's shared timing and limits: nothing outside common/config.py writes a literal for them
SHARED = set(TimingConfig.model_fields) | set(LimitsConfig.model_fields)
SHARED_OWNERS = {"TimingConfig", "LimitsConfig", "ExpertConfig"}  # ExpertConfig: see OWN_MEANING


def _literal(node: ast.AST | None):
    """The literal a default is written as (numbers and tuples of numbers), else None."""
    if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "Field" and node.args:
        return _literal(node.args[0])
    if isinstance(node, ast.Constant) and type(node.value) in (int, float):
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        v = _literal(node.operand)
        return None if v is None else -v
    if isinstance(node, ast.Tuple) and node.elts:
        vals = [_literal(e) for e in node.elts]
        return None if any(v is None for v in vals) else tuple(vals)
    return None


def _defaults():
    """(name, owner, literal, where) for every class field and function parameter default."""
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT)
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ClassDef):
                    for st in node.body:
                        if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name):
                            v = _literal(st.value)
                            if v is not None:
                                out.append((st.target.id, node.name, v, f"{rel}:{st.lineno}"))
                elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    a = node.args
                    pos = a.posonlyargs + a.args
                    pairs = list(zip(pos[len(pos) - len(a.defaults) :], a.defaults)) + list(
                        zip(a.kwonlyargs, a.kw_defaults)
                    )
                    for arg, d in pairs:
                        v = _literal(d)
                        if v is not None:
                            out.append((arg.arg, f"{node.name}()", v, f"{rel}:{node.lineno}"))
    return out


def test_the_scan_sees_the_stack_defaults():
    found = {(name, owner) for name, owner, _, _ in _defaults()}
    assert ("dt", "TimingConfig") in found and ("v_max", "LimitsConfig") in found  # the scan works


def test_no_parameter_has_a_second_literal_default_in_another_class():
    by_name = defaultdict(dict)
    for name, owner, value, where in _defaults():
        if not owner.endswith("()"):
            by_name[name][owner] = (value, where)
    repeated = []
    for name, owners in by_name.items():
        if len(owners) < 2:
            continue
        allowed = OWN_MEANING.get(name, (set(), ""))[0]
        extra = set(owners) - allowed
        if len(extra) > 1 or (extra and allowed & set(owners)):
            repeated.append(f"{name}: " + ", ".join(f"{o} = {v!r} ({w})" for o, (v, w) in sorted(owners.items())))
    assert not repeated, "defaults written twice (take one from the other):\n" + "\n".join(repeated)


def test_shared_timing_and_limits_are_written_only_in_the_stack_config():
    stray = [
        f"{name} = {v!r} in {owner} ({where})"
        for name, owner, v, where in _defaults()
        if name in SHARED and owner not in SHARED_OWNERS
    ]
    assert not stray, "use common.config.DEFAULT_TIMING / DEFAULT_LIMITS:\n" + "\n".join(stray)


@pytest.mark.parametrize(
    "stack", [StackConfig(), load_config(ROOT / "config" / "stack.yaml", env={})], ids=["defaults", "config/stack.yaml"]
)
def test_algorithm_objects_built_alone_are_the_ones_the_services_run(stack):
    from services.planner.collision import SceneParams
    from services.planner.ego import EgoParams, Limits
    from services.planner.server import PlannerParams, algorithm_params
    from services.planner.trigger import TriggerParams
    from services.refiner.optimize import RefineParams
    from services.refiner.server import RefinerParams, refine_params

    planner = PlannerParams(**{k: v for k, v in stack.service("planner").params.items() if k != "mode"})
    assert algorithm_params(stack, planner) == (SceneParams(), Limits(), TriggerParams(), EgoParams())
    refiner = RefinerParams(**{k: v for k, v in stack.service("refiner").params.items() if k != "mode"})
    assert refine_params(stack, refiner) == RefineParams()
    assert ExecutorConfig.from_stack(stack.timing, stack.limits, stack.watchdog) == ExecutorConfig()


def test_the_executor_takes_every_limit_it_has_from_the_stack():
    limits = LimitsConfig(**{name: getattr(DEFAULT_LIMITS, name) for name in LimitsConfig.model_fields})
    changed = limits.model_copy(
        update={"v_max": 0.3, "w_max": 1.0, "following_error_m": 0.2, "workspace_hi": (0.7, 0.4, 0.5)}
    )
    cfg = ExecutorConfig.from_stack(DEFAULT_TIMING, changed)
    own = {f.name for f in dataclasses.fields(ExecutorConfig)}
    for name in set(LimitsConfig.model_fields) & own:
        want = getattr(changed, name)
        assert getattr(cfg, name) == (tuple(want) if isinstance(want, (tuple, list)) else want), name
