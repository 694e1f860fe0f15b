"""Metrics on synthetic data with known values (lago/eval/metrics.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lago.eval import metrics as M


# ----------------------------------------------------------------------------- SR / ATR
def test_success_rate_and_atr_hand_made():
    outcomes = ["success", "failure", "success", "timeout", "aborted"]
    assert M.success_rate(outcomes) == pytest.approx(0.4)
    assert M.success_rate([True, False, True, True]) == pytest.approx(0.75)
    times = [10.0, 30.0, 14.0, 30.0, 5.0]
    succ = [o == "success" for o in outcomes]
    assert M.average_time(times, succ) == pytest.approx(12.0)
    assert math.isnan(M.average_time([3.0, 4.0], [False, False]))


def test_sr_atr_bad_input():
    with pytest.raises(ValueError, match="outcomes"):
        M.success_rate([])
    with pytest.raises(ValueError, match="outcomes"):
        M.success_rate(["win"])
    with pytest.raises(ValueError, match="times_s"):
        M.average_time([1.0, 2.0], [True])


# ----------------------------------------------------------------------------- ISJ
def test_isj_constant_jerk_curve():
    j, T, dt = 2.5, 4.0, 0.01
    t = np.arange(0.0, T + dt / 2, dt)
    p = np.zeros((t.size, 3))
    p[:, 1] = j * t**3 / 6.0  # constant jerk j along y
    val = M.isj(p, dt)
    assert val == pytest.approx(j**2 * T, rel=0.01)
    # the discrete sum is exact on a cubic: (M - 3) jerk samples of j², each dt long
    assert val == pytest.approx(j**2 * (t.size - 3) * dt, rel=1e-6)


def test_isj_zero_on_quadratic_and_scales_with_jerk():
    dt = 0.01
    t = np.arange(0, 2, dt)
    quad = np.stack([0.3 + 0.1 * t + 0.7 * t**2, np.zeros_like(t), np.zeros_like(t)], -1)
    assert M.isj(quad, dt) == pytest.approx(0.0, abs=1e-6)
    cub = np.stack([t**3, t**3, np.zeros_like(t)], -1)  # jerk 6 on two axes -> |j|² = 72
    assert M.isj(cub, dt) == pytest.approx(72.0 * (t.size - 3) * dt, rel=1e-6)
    assert M.isj(cub[:3], dt) == 0.0  # too short for a third difference


def test_isj_bad_input():
    with pytest.raises(ValueError, match="dt"):
        M.isj(np.zeros((10, 3)), 0.0)
    p = np.zeros((10, 3))
    p[4, 0] = np.nan
    with pytest.raises(ValueError, match="positions"):
        M.isj(p, 0.01)


def _smooth_path(t):
    """A smooth 3-D reach: jerk varies along the path (not a cubic, where any grid is exact)."""
    return np.stack([0.4 + 0.15 * np.sin(1.3 * t), 0.1 * np.cos(2.1 * t) - 0.1, 0.3 + 0.05 * np.sin(0.7 * t + 0.4)], -1)


def _skipped_times(rng, dt=0.01, T=6.0, stalls=12, max_skip=15, jitter=0.3):
    """Send times of a realtime log: ticks dt apart with jitter, and stalls that skip ticks."""
    n = np.arange(int(round(T / dt)))
    keep = np.ones(n.size, dtype=bool)
    for s in rng.integers(5, n.size - max_skip - 5, size=stalls):
        keep[s : s + rng.integers(1, max_skip + 1)] = False
    return (n[keep] + rng.uniform(0.0, jitter, size=int(keep.sum()))) * dt


def test_isj_uniform_times_match_the_period_formula():
    rng = np.random.default_rng(0)
    dt = 0.01
    t = np.arange(300) * dt
    p = _smooth_path(t) + rng.normal(0.0, 1e-4, size=(t.size, 3))  # noisy: no formula is exact here
    assert M.isj(p, t=t) == pytest.approx(M.isj(p, dt), rel=1e-9)
    assert M.isj(p[:, 0], t=t + 5.0) == pytest.approx(M.isj(p[:, 0], dt), rel=1e-9)  # an offset changes nothing
    assert M.isj(p[:3], t=t[:3]) == 0.0


def test_isj_divided_differences_exact_on_a_cubic_at_any_spacing():
    rng = np.random.default_rng(1)
    t = np.cumsum(rng.uniform(0.005, 0.05, size=200))
    p = np.stack([2.5 * t**3 / 6.0 + 0.3 * t**2, np.zeros_like(t), -(t**3)], -1)  # |jerk|² = 2.5² + 6²
    assert M.isj(p, t=t) == pytest.approx((2.5**2 + 36.0) * (t[-2] - t[1]), rel=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_isj_on_logged_times_with_skipped_ticks_stays_close_to_uniform(seed):
    rng = np.random.default_rng(seed)
    dt = 0.01
    t_u = np.arange(int(round(6.0 / dt))) * dt
    ref = M.isj(_smooth_path(t_u), dt)
    t = _skipped_times(rng, dt=dt)
    assert t.size < t_u.size - 12  # ticks were skipped
    p = _smooth_path(t)
    assert M.isj(p, t=t) == pytest.approx(ref, rel=0.02)
    # taking the samples as one period apart is what made the reported figure wrong
    assert M.isj(p, dt) > 10 * ref


def test_isj_times_bad_input():
    p = np.zeros((10, 3))
    t = np.arange(10) * 0.01
    with pytest.raises(ValueError, match="either dt"):
        M.isj(p)
    with pytest.raises(ValueError, match="either dt"):
        M.isj(p, 0.01, t=t)
    for bad in (np.r_[t[:4], np.nan, t[5:]], np.r_[t[:4], t[3], t[5:]], t[::-1], np.r_[t[:4], np.inf, t[5:]]):
        with pytest.raises(ValueError, match="t: "):
            M.isj(p, t=bad)
    with pytest.raises(ValueError, match="t: expected shape"):
        M.isj(p, t=t[:-1])


def _log_of(t, step_period=0.1):
    """episode_metrics inputs for a smooth command at the times ``t`` (no chunk boundaries)."""
    cmd = np.zeros((t.size, 10))
    cmd[:, :3] = _smooth_path(t)
    arrays = {
        "log_t": t,
        "log_step": np.floor(t / step_period + 1e-9).astype(np.int64),
        "log_cmd": cmd,
        "log_ee_pos": cmd[:, :3].copy(),
        "b_committed": np.zeros((0, 4, 10)),
        "b_new": np.zeros((0, 4, 10)),
        "b_delta": np.zeros(0, dtype=np.int64),
        "b_accepted": np.zeros(0, dtype=bool),
    }
    return arrays, {"outcome": "success", "time_s": float(t[-1])}


def test_episode_metrics_uses_the_logged_times():
    dt = 0.01
    t_u = np.arange(600) * dt
    a_u, s_u = _log_of(t_u)
    m_u = M.episode_metrics(a_u, s_u)
    assert m_u["isj"] == pytest.approx(M.isj(a_u["log_cmd"][:, :3], dt), rel=1e-9)  # uniform: as before
    assert m_u["isj_action"] == pytest.approx(M.isj(a_u["log_cmd"][::10, :3], 0.1), rel=1e-9)
    assert m_u["isj_dropped"] == 0
    a, s = _log_of(_skipped_times(np.random.default_rng(7), dt=dt))
    m = M.episode_metrics(a, s)
    assert m["isj"] == pytest.approx(m_u["isj"], rel=0.02)
    assert m["isj_ee"] == pytest.approx(m_u["isj_ee"], rel=0.05)
    assert m["isj_action"] == pytest.approx(m_u["isj_action"], rel=0.1)
    # an old log without times: one sample per control period (dt_control), as before
    old = {k: v for k, v in a.items() if k != "log_t"}
    assert M.episode_metrics(old, s)["isj"] == pytest.approx(M.isj(a["log_cmd"][:, :3], dt), rel=1e-9)
    assert M.episode_metrics(old, s, dt_control=0.02)["isj"] == pytest.approx(
        M.isj(a["log_cmd"][:, :3], 0.02), rel=1e-9
    )
    with pytest.raises(ValueError, match="dt_control"):
        M.episode_metrics(old, s, dt_control=None)


def test_episode_metrics_skips_samples_with_bad_times():
    t = np.arange(600) * 0.01
    a, s = _log_of(t)
    clean = M.episode_metrics(a, s)
    bad = dict(a, log_t=t.copy())
    bad["log_t"][100] = np.nan  # a lost stamp
    bad["log_t"][200] = bad["log_t"][199]  # a repeated one
    bad["log_t"][300] = bad["log_t"][250]  # one that goes back
    bad["log_t"][400] = np.inf
    m = M.episode_metrics(bad, s)
    assert m["isj_dropped"] == 4
    assert np.isfinite(m["isj"]) and m["isj"] == pytest.approx(clean["isj"], rel=0.02)
    assert np.isfinite(m["isj_action"]) and np.isfinite(m["isj_ee"])
    # no usable time at all: undefined (NaN, left out of the run mean), never a crash
    none = M.episode_metrics(dict(a, log_t=np.full(t.size, np.nan)), s)
    assert math.isnan(none["isj"]) and math.isnan(none["isj_ee"]) and none["isj_dropped"] == t.size
    assert M.aggregate([none, clean])["isj"] == pytest.approx(clean["isj"])
    with pytest.raises(ValueError, match="log_t"):
        M.episode_metrics(dict(a, log_t=t[:-1]), s)


# ----------------------------------------------------------------------------- CON
def _blocks(rng, B=3, T_f=4, D=10):
    committed = rng.uniform(-0.5, 0.5, size=(B, T_f, D))
    committed[..., 0:3] = rng.uniform([0.3, -0.3, 0.1], [0.7, 0.3, 0.5], size=(B, T_f, 3))
    return committed


def test_con_known_offset_metres_and_normalized():
    rng = np.random.default_rng(0)
    committed = _blocks(rng)
    offset = np.array([0.03, -0.04, 0.0])  # 5 cm per step
    new = committed.copy()
    new[..., 0:3] += offset
    T_f = committed.shape[1]
    # Frobenius norm of the (T_f, D) difference block: sqrt(T_f) * |offset|
    assert M.con_pos(committed, new) == pytest.approx(math.sqrt(T_f) * 0.05, rel=1e-9)
    assert M.con_pos(committed, new, reduce="step_mean") == pytest.approx(0.05, rel=1e-9)
    assert M.con(committed, new) == pytest.approx(math.sqrt(T_f) * 0.05, rel=1e-9)
    # normalized: x range 0.5 m -> factor 4, y range 0.2 m -> factor 10, z constant dim -> factor 1
    lo = np.full(10, -1.0)
    hi = np.full(10, 1.0)
    lo[:3], hi[:3] = [0.3, -0.1, 0.2], [0.8, 0.1, 0.2]
    per_step = math.hypot(4 * 0.03, 10 * 0.04)
    assert M.con(committed, new, scale=(lo, hi)) == pytest.approx(math.sqrt(T_f) * per_step, rel=1e-9)
    # position CON is never normalized
    assert M.con_pos(committed, new) == pytest.approx(math.sqrt(T_f) * 0.05)


def test_con_skips_uncommitted_and_masked_boundaries():
    rng = np.random.default_rng(1)
    committed = _blocks(rng, B=3)
    new = committed.copy()
    new[0, :, 0] += 0.1  # boundary 0: 0.1 per step -> 0.2 Frobenius
    new[1, :, 0] += 0.3  # boundary 1 gets masked out
    new[2, :, 0] += 7.0  # boundary 2 has nothing committed
    committed[2] = np.nan
    assert M.con_pos(committed, new, mask=[True, False, True]) == pytest.approx(0.2)
    assert M.con_pos(committed, new) == pytest.approx((0.2 + 0.6) / 2)
    assert math.isnan(M.con_pos(committed, new, mask=[False, False, True]))


def test_con_bad_input():
    c = np.zeros((2, 4, 10))
    with pytest.raises(ValueError, match="new"):
        M.con(c, np.zeros((2, 3, 10)))
    bad = np.zeros((2, 4, 10))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="new"):
        M.con(c, bad)
    with pytest.raises(ValueError, match="scale"):
        M.con(c, c, scale=(np.zeros(3), np.ones(3)))
    with pytest.raises(ValueError, match="reduce"):
        M.con(c, c, reduce="max")


def test_action_scale_from_normalizer_matches_affine():
    rng = np.random.default_rng(2)
    x = rng.uniform(-2, 3, size=(50, 10))
    x[:, 5] = 0.7  # a constant dim
    lo, hi = x.min(0), x.max(0)
    rngs = hi - lo
    const = rngs < M.RANGE_EPS
    scale = np.where(const, 1.0, 2.0 / np.where(const, 1.0, rngs))
    offset = np.where(const, -(lo + hi) / 2.0, -1.0 - scale * lo)
    lo2, hi2 = M.action_scale_from_normalizer({"scale": scale.tolist(), "offset": offset.tolist()})
    a, b = x[None, :4], x[None, 4:8]
    want = np.sqrt(np.sum(((a - b) * scale) ** 2))
    assert M.con(a, b, scale=(lo2, hi2)) == pytest.approx(want, rel=1e-9)


# ----------------------------------------------------------------------------- δ, latency
def test_delta_histogram_and_percentiles():
    h = M.delta_histogram([0, 1, 1, 3, 3, 3, 9, 20], max_delta=5)
    assert h.tolist() == [1, 2, 0, 3, 0, 2]
    assert M.delta_histogram([], 3).tolist() == [0, 0, 0, 0]
    with pytest.raises(ValueError, match="deltas"):
        M.delta_histogram([-1], 3)
    lat = M.latency_percentiles(np.arange(1, 101), qs=(50, 99))
    assert lat["n"] == 100 and lat["max"] == 100.0 and lat["mean"] == pytest.approx(50.5)
    assert lat["p50"] == pytest.approx(50.5) and lat["p99"] == pytest.approx(99.01)
    assert M.latency_percentiles([])["n"] == 0
    with pytest.raises(ValueError, match="values"):
        M.latency_percentiles([1.0, float("inf")])


# ----------------------------------------------------------------------------- episodes
def synthetic_episode(
    ep: int = 0,
    outcome: str = "success",
    offset: float = 0.02,
    jerk: float = 0.05,
    T_f: int = 4,
    n_bound: int = 4,
    stale_last: bool = True,
    sources=None,
):
    """An episode in the simulator's log layout with known CON (metres) and ISJ."""
    dt = 0.01
    M_ticks = 400
    t = np.arange(M_ticks) * dt
    cmd = np.zeros((M_ticks, 10))
    cmd[:, 0] = 0.4 + jerk * t**3 / 6.0
    cmd[:, 1] = 0.0
    cmd[:, 2] = 0.3
    cmd[:, 3], cmd[:, 7], cmd[:, 9] = 1.0, 1.0, 1.0
    obs = np.arange(n_bound) * 6
    committed = np.full((n_bound, T_f, 10), np.nan)
    new = np.zeros((n_bound, T_f, 10))
    for b, s in enumerate(obs):
        idx = np.minimum((s + np.arange(T_f)) * 10, M_ticks - 1)
        new[b] = cmd[idx]
        if b > 0:
            committed[b] = cmd[idx]
            committed[b, :, 1] += offset  # the known overlap error, along y
    accepted = np.ones(n_bound, dtype=bool)
    if stale_last:
        accepted[-1] = False
        committed[-1, :, 1] += 1.0  # a stale boundary must not count
    src = sources or ["policy"] * n_bound
    arrays = {
        "log_t": t,
        "log_tau": t / 0.1,
        "log_step": (t / 0.1 + 1e-9).astype(np.int64),
        "log_cmd": cmd,
        "log_ee_pos": cmd[:, :3].copy(),
        "log_chunk": np.where(t < 0.05, -1, 1).astype(np.int64),
        "log_flags": np.zeros(M_ticks, dtype=np.int64),
        "b_obs_step": obs,
        "b_effect": obs + 2,
        "b_delta": np.full(n_bound, 2),
        "b_accepted": accepted,
        "b_committed": committed,
        "b_new": new,
        "b_source": np.array(src),
        "b_refined": np.ones(n_bound, dtype=bool),
        "obstacles": json.dumps(
            [{"kind": "box", "pos": [0.5, 0.1, 0.1], "quat": [1, 0, 0, 0], "size": [0.03, 0.05, 0.1]}]
        ),
    }
    summary = {
        "episode": ep,
        "seed": 100 + ep,
        "task": "pick_place",
        "outcome": outcome,
        "time_s": M_ticks * dt,
        "steps": 40.0,
        "collisions": 1.0,
        "starvation": 2.0,
        "stale": float(np.sum(~accepted)),
        "chunks": float(np.sum(accepted)),
        "wall_s": 1.0,
    }
    expect = {"con_pos_m": math.sqrt(T_f) * offset, "isj": jerk**2 * (M_ticks - 3) * dt}
    return arrays, summary, expect


def test_episode_metrics_known_values():
    arrays, summary, expect = synthetic_episode(offset=0.02, jerk=1.5)
    m = M.episode_metrics(arrays, summary)
    assert m["con_pos_m"] == pytest.approx(expect["con_pos_m"])
    assert m["con"] == pytest.approx(expect["con_pos_m"])  # only y differs, raw actions
    assert m["con_space"] == "raw"
    assert m["isj"] == pytest.approx(expect["isj"], rel=1e-6)
    # the same cubic sampled at the action period: finite differences stay exact
    n_action = len(arrays["log_cmd"][::10])
    assert m["isj_action"] == pytest.approx(1.5**2 * (n_action - 3) * 0.1, rel=1e-6)
    assert m["n_boundaries"] == 4 and m["n_con"] == 2
    assert m["sources"] == {"policy": 3}
    assert m["deltas"] == [2, 2, 2, 2] and m["stale_deltas"] == [2]
    assert m["success"] and m["stale"] == 1.0
    lo, hi = np.full(10, -1.0), np.full(10, 1.0)
    lo[1], hi[1] = -0.1, 0.1  # y range 0.2 m -> factor 10
    mn = M.episode_metrics(arrays, summary, scale=(lo, hi))
    assert mn["con"] == pytest.approx(10 * expect["con_pos_m"]) and mn["con_space"] == "normalized"
    assert mn["con_pos_m"] == pytest.approx(expect["con_pos_m"])


def test_episode_metrics_rejects_bad_input():
    arrays, summary, _ = synthetic_episode()
    with pytest.raises(ValueError, match="summary"):
        M.episode_metrics(arrays, {**summary, "outcome": "meh"})
    bad = dict(arrays)
    del bad["b_new"]
    with pytest.raises(ValueError, match="b_new"):
        M.episode_metrics(bad, summary)


def test_aggregate_keys_and_values():
    eps = []
    for i, (oc, off) in enumerate([("success", 0.01), ("failure", 0.03), ("success", 0.02)]):
        a, s, _ = synthetic_episode(ep=i, outcome=oc, offset=off)
        s["time_s"] = [10.0, 30.0, 20.0][i]
        eps.append(M.episode_metrics(a, s))
    agg = M.aggregate(eps)
    for k in M.AGGREGATE_KEYS:
        assert k in agg
    assert agg["episodes"] == 3
    assert agg["sr"] == pytest.approx(2 / 3)
    assert agg["atr_s"] == pytest.approx(15.0)
    assert agg["con_pos_m"] == pytest.approx(2 * 0.02)  # mean of sqrt(4)*{0.01, 0.03, 0.02}
    assert agg["con_pos_m_success"] == pytest.approx(2 * 0.015)
    assert agg["collisions"] == 3.0 and agg["starvation"] == 6.0 and agg["stale"] == 3.0
    assert agg["delta_hist"][2] == 12 and sum(agg["delta_hist"]) == 12
    assert agg["outcomes"] == {"success": 2, "failure": 1, "timeout": 0, "aborted": 0}
    assert agg["sr_ci95"] == pytest.approx(list(M.wilson_interval(2, 3)))
    with pytest.raises(ValueError, match="episodes"):
        M.aggregate([])


def test_wilson_interval_properties():
    # the value every report in this project quotes for 43 of 50
    assert M.wilson_interval(43, 50) == pytest.approx((0.738, 0.930), abs=5e-4)
    for k, n in ((0, 50), (50, 50), (1, 1), (7, 20)):
        lo, hi = M.wilson_interval(k, n)
        assert 0.0 <= lo <= k / n <= hi <= 1.0 and hi - lo > 0
    assert M.wilson_interval(0, 50)[0] == 0.0 and M.wilson_interval(50, 50)[1] == 1.0
    # more rollouts, a narrower interval at the same rate
    assert np.ptp(M.wilson_interval(40, 50)) < np.ptp(M.wilson_interval(8, 10))
    for k, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError, match="wilson_interval"):
            M.wilson_interval(k, n)


def test_load_run_roundtrip(tmp_path):
    for i in (1, 0):
        a, s, _ = synthetic_episode(ep=i)
        np.savez_compressed(tmp_path / f"episode_{i:04d}.npz", **a)
        (tmp_path / f"episode_{i:04d}.json").write_text(json.dumps(s))
    run = M.load_run(tmp_path)
    assert [s["episode"] for _, s in run] == [0, 1]
    log, summary = run[0]  # files without a schema entry: version 1, same fields
    assert log.schema == 1
    assert log.committed.shape == (4, 4, 10) and log.source[0] == "policy"
    assert M.parse_obstacles(log)[0]["kind"] == "box"
    m = M.episode_metrics(log, summary)
    assert m["con_pos_m"] == pytest.approx(2 * 0.02)
    with pytest.raises(ValueError, match="episode"):
        M.load_episode(tmp_path, 7)


def test_path_shape_tells_a_staircase_from_a_diagonal():
    from lago.eval.metrics import path_shape

    t = np.linspace(0.0, 1.0, 101)[:, None]
    z = 0.0 * t
    stair = np.concatenate([np.c_[0.3 * t, z, z], np.c_[0.3 + z, 0.2 * t, z]])
    s = path_shape(stair)
    assert s["aligned_frac"] == 1.0 and abs(s["length_m"] - 0.5) < 0.01
    d = path_shape(np.c_[0.3 * t, 0.2 * t, z])
    assert d["aligned_frac"] == 0.0 and abs(d["length_m"] - np.hypot(0.3, 0.2)) < 1e-9
    # pauses count for neither figure; a path that never moves has no alignment
    paused = np.concatenate([np.repeat(stair[:1], 50, axis=0), stair])
    assert path_shape(paused) == pytest.approx(s, abs=0.01)
    assert np.isnan(path_shape(np.zeros((30, 3)))["aligned_frac"])
    with pytest.raises(ValueError, match="positions"):
        path_shape(np.zeros((5, 2)))


def test_contact_onsets_per_body_are_summed_and_shown():
    from lago.eval.report import format_table

    eps = []
    for i, by_body in enumerate([{"collisions_hand": 2.0, "collisions_link6": 1.0}, {"collisions_hand": 1.0}, {}]):
        a, s, _ = synthetic_episode(ep=i)
        eps.append(M.episode_metrics(a, {**s, **by_body}))
    assert eps[0]["collisions_by_body"] == {"hand": 2.0, "link6": 1.0} and eps[2]["collisions_by_body"] == {}
    agg = M.aggregate(eps)
    assert agg["collisions_by_body"] == {"hand": 3.0, "link6": 1.0}
    assert "collisions by body" in format_table(agg) and "hand=3" in format_table(agg)
    assert "collisions by body" not in format_table(M.aggregate(eps[2:]))  # no counts, no row


def test_contact_onsets_are_counted_by_the_source_of_the_chunk_that_drove_their_tick():
    arrays, summary, _ = synthetic_episode(sources=["policy", "local_filter", "planner", "policy"])
    arrays["b_request_id"] = np.arange(4)  # log_chunk is -1 for the first 5 ticks, then chunk 1
    summary["contact_onsets"] = [[2, "hand"], [100, "hand"], [101, "link6"], [10_000, "hand"], ["x"]]
    m = M.episode_metrics(arrays, summary)
    assert m["collisions_by_source"] == {"hold": 1.0, "local_filter": 2.0, "unknown": 1.0}
    summary["contact_onsets"] = 7  # a malformed summary: no figure, no crash
    assert M.episode_metrics(arrays, summary)["collisions_by_source"] == {}
    summary.pop("contact_onsets")
    assert M.episode_metrics(arrays, summary)["collisions_by_source"] == {}
    agg = M.aggregate(
        [
            dict(M.episode_metrics(arrays, {**summary, "contact_onsets": [[100, "hand"]]})),
            dict(M.episode_metrics(arrays, {**summary, "contact_onsets": [[3, "hand"]]})),
        ]
    )
    assert agg["collisions_by_source"] == {"hold": 1.0, "local_filter": 1.0}
