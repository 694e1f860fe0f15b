"""Trajectory: evaluation, clamping, sampling, construction from keypoints, dict round trip."""

from __future__ import annotations

import numpy as np
import pytest

from common.trajectory import Trajectory


def _random_traj(seed=0, n=4, d=3, t0=2.5):
    rng = np.random.default_rng(seed)
    return Trajectory(t0=t0, durations=rng.uniform(0.5, 2.0, n), coeffs=rng.normal(size=(n, d, 6)))


def _manual(traj: Trajectory, t: float, order: int) -> np.ndarray:
    rel = min(max(t - traj.t0, 0.0), traj.duration)
    knots = np.concatenate([[0.0], np.cumsum(traj.durations)])
    i = min(int(np.searchsorted(knots, rel, side="right") - 1), traj.n_pieces - 1)
    tau = rel - knots[i]
    poly = np.polynomial.polynomial
    return np.array(
        [
            poly.polyval(tau, poly.polyder(traj.coeffs[i, d], order)) if order else poly.polyval(tau, traj.coeffs[i, d])
            for d in range(traj.dim)
        ]
    )


def test_derived_properties():
    tr = _random_traj()
    assert tr.n_pieces == 4 and tr.dim == 3
    assert tr.t_end == pytest.approx(2.5 + tr.durations.sum())


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_evaluate_matches_polynomials(order):
    tr = _random_traj(seed=1)
    ts = np.linspace(tr.t0, tr.t_end, 37)
    got = tr.evaluate(ts, order)
    assert got.shape == (37, 3)
    want = np.stack([_manual(tr, t, order) for t in ts])
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
    scalar = tr.evaluate(float(ts[5]), order)
    assert scalar.shape == (3,)
    np.testing.assert_allclose(scalar, want[5], rtol=1e-10, atol=1e-10)


def test_derivatives_match_finite_differences():
    tr = _random_traj(seed=2)
    t = tr.t0 + 0.3 * tr.durations[0]
    h = 1e-5
    for order in range(3):
        fd = (tr.evaluate(t + h, order) - tr.evaluate(t - h, order)) / (2 * h)
        np.testing.assert_allclose(tr.evaluate(t, order + 1), fd, rtol=1e-6, atol=1e-6)


def test_clamping_outside_range():
    tr = _random_traj(seed=3)
    np.testing.assert_array_equal(tr.evaluate(tr.t0 - 5.0), tr.evaluate(tr.t0))
    np.testing.assert_array_equal(tr.evaluate(tr.t_end + 3.0), tr.evaluate(tr.t_end))
    # Derivatives are those at the end, not zero.
    v_end = tr.evaluate(tr.t_end, 1)
    np.testing.assert_array_equal(tr.evaluate(tr.t_end + 1.0, 1), v_end)
    assert np.any(v_end != 0.0)
    # The end value is the last piece evaluated at its full duration.
    last = tr.coeffs[-1] @ (tr.durations[-1] ** np.arange(6))
    np.testing.assert_allclose(tr.evaluate(tr.t_end), last, rtol=1e-12)


def test_sample_steps_and_sample_grid():
    tr = Trajectory.from_keypoints(3.0, np.arange(12, dtype=float).reshape(6, 2), kind="linear")
    steps = tr.sample_steps()
    assert steps.shape == (6, 2)
    np.testing.assert_allclose(steps, np.arange(12, dtype=float).reshape(6, 2))
    tr2 = Trajectory(t0=0.5, durations=np.array([1.2, 1.7]), coeffs=np.ones((2, 1, 1)))
    np.testing.assert_array_equal(tr2.step_times(), [1.0, 2.0, 3.0])
    g = tr.sample(100.0, dt_s=0.1)  # 10 samples per step over 5 steps, ends included
    assert g.shape == (51, 2)
    np.testing.assert_allclose(g[::10], steps, atol=1e-12)
    np.testing.assert_allclose(g[5], [1.0, 2.0], atol=1e-12)  # halfway through the first piece


def test_from_keypoints_linear_and_cubic():
    rng = np.random.default_rng(4)
    kp = rng.normal(size=(7, 4))
    lin = Trajectory.from_keypoints(10.0, kp, kind="linear")
    np.testing.assert_allclose(lin.sample_steps(), kp, atol=1e-12)
    np.testing.assert_allclose(lin.evaluate(10.5), 0.5 * (kp[0] + kp[1]), atol=1e-12)
    cub = Trajectory.from_keypoints(10.0, kp, kind="cubic")
    np.testing.assert_allclose(cub.sample_steps(), kp, atol=1e-12)
    knots = 10.0 + np.arange(1, 6)
    for order in (1, 2):  # C² at the interior knots
        np.testing.assert_allclose(cub.evaluate(knots - 1e-9, order), cub.evaluate(knots + 1e-9, order), atol=1e-6)
    np.testing.assert_allclose(cub.evaluate(10.0, 2), 0.0, atol=1e-12)  # natural ends
    np.testing.assert_allclose(cub.evaluate(16.0, 2), 0.0, atol=1e-12)
    assert np.max(np.abs(cub.coeffs[..., 4:])) == 0.0


def test_to_dict_round_trip():
    tr = _random_traj(seed=5)
    d = tr.to_dict()
    assert set(d) == {"t0", "durations", "coeffs"}
    assert isinstance(d["t0"], float) and d["coeffs"].dtype == np.float64
    back = Trajectory.from_dict(d)
    assert back == tr
    ts = np.linspace(tr.t0 - 1, tr.t_end + 1, 25)
    np.testing.assert_array_equal(back.evaluate(ts), tr.evaluate(ts))


def test_arrays_are_read_only_copies():
    dur = np.ones(2)
    tr = Trajectory(t0=0.0, durations=dur, coeffs=np.zeros((2, 1, 6)))
    dur[0] = -1.0  # the caller's array is not shared
    assert tr.durations[0] == 1.0
    with pytest.raises(ValueError):
        tr.durations[0] = 3.0


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(t0=float("nan"), durations=np.ones(2), coeffs=np.zeros((2, 3, 6))), "t0"),
        (dict(t0=0.0, durations=np.array([1.0, 0.0]), coeffs=np.zeros((2, 3, 6))), "durations"),
        (dict(t0=0.0, durations=np.array([1.0, -2.0]), coeffs=np.zeros((2, 3, 6))), "durations"),
        (dict(t0=0.0, durations=np.array([1.0, np.nan]), coeffs=np.zeros((2, 3, 6))), "durations"),
        (dict(t0=0.0, durations=np.ones((2, 1)), coeffs=np.zeros((2, 3, 6))), "durations"),
        (dict(t0=0.0, durations=np.ones(3), coeffs=np.zeros((2, 3, 6))), "coeffs"),
        (dict(t0=0.0, durations=np.ones(2), coeffs=np.zeros((2, 3, 7))), "coeffs"),
        (dict(t0=0.0, durations=np.ones(2), coeffs=np.full((2, 3, 6), np.inf)), "coeffs"),
        (dict(t0=0.0, durations=np.ones(2), coeffs=np.zeros((2, 6))), "coeffs"),
    ],
)
def test_validation_errors_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        Trajectory(**kwargs)


def test_other_errors():
    tr = _random_traj()
    with pytest.raises(ValueError, match="order"):
        tr.evaluate(0.0, order=4)
    with pytest.raises(ValueError, match="t"):
        tr.evaluate(np.array([np.nan]))
    with pytest.raises(ValueError, match="kind"):
        Trajectory.from_keypoints(0.0, np.zeros((3, 2)), kind="quintic")
    with pytest.raises(ValueError, match="keypoints"):
        Trajectory.from_keypoints(0.0, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="keypoints"):
        Trajectory.from_keypoints(0.0, np.array([[0.0, np.nan], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="coeffs"):
        Trajectory.from_dict({"t0": 0.0, "durations": np.ones(1)})
    with pytest.raises(ValueError, match="rate_hz"):
        tr.sample(0.0)


def test_plan_pva_from_the_trajectory_else_the_committed_values():
    from common.trajectory import command_pva, plan_pva

    kp = np.zeros((4, 10))
    kp[:, 0] = [0.1, 0.2, 0.4, 0.7]
    tr = Trajectory.from_keypoints(5.0, kp, "linear")
    np.testing.assert_allclose(plan_pva(6, tr, lambda k: None), tr.evaluate_pva(6.0))
    values = {k: kp[k - 5] for k in range(5, 9)}
    # beyond the trajectory: backward differences of what is committed, as far back as it goes
    pva = plan_pva(7, None, values.get)
    np.testing.assert_allclose(pva[:, 0], [0.4, 0.2, 0.1])
    np.testing.assert_allclose(plan_pva(5, None, values.get)[:, 0], [0.1, 0.0, 0.0])
    assert plan_pva(9, tr, values.get) is None  # nothing committed there
    base = np.arange(10.0)
    c = command_pva(base, [1.0, 2.0, 3.0], [0.5, 0.0, 0.0], [2.0, 0.0, 0.0], 0.1)
    np.testing.assert_allclose(c[0], np.r_[1.0, 2.0, 3.0, base[3:]])
    np.testing.assert_allclose(c[1:, 0], [0.05, 0.02])


def test_joined_starts_at_the_given_state_and_is_unchanged_after_the_blend():
    rng = np.random.default_rng(3)
    tr = Trajectory.from_keypoints(5.0, rng.normal(size=(12, 4)).cumsum(0) * 0.01, kind="cubic")
    pva = tr.evaluate_pva(7.3) + rng.normal(size=(3, 4)) * [[0.05], [0.01], [0.002]]
    j = tr.joined(7.3, pva, 3.0)
    assert j.t0 == 7.3 and j.t_end == tr.t_end
    np.testing.assert_allclose(j.evaluate_pva(7.3), pva, atol=1e-12)
    after = np.linspace(10.3, tr.t_end, 40)
    np.testing.assert_allclose(j.evaluate(after), tr.evaluate(after), atol=1e-12)
    # C² everywhere: no jump in value, velocity or acceleration on a fine grid
    t = np.linspace(7.3, tr.t_end, 4001)
    for order, bound in ((0, 1e-3), (1, 1e-3), (2, 2e-3)):
        assert np.abs(np.diff(j.evaluate(t, order), axis=0)).max() < bound
    # a blend longer than what is left ends with the trajectory
    assert tr.joined(14.5, tr.evaluate_pva(14.5), 3.0).t_end == tr.t_end
    with pytest.raises(ValueError, match="t:"):
        tr.joined(tr.t_end, pva, 1.0)
    with pytest.raises(ValueError, match="pva"):
        tr.joined(7.3, pva[:, :2], 1.0)
