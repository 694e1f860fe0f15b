"""The inference service's noise seed follows the episode and observation step, not the run's
request counter: a re-run with one request more earlier on answers the same observation alike."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import StackConfig
from common.messages import PolicyRequest
from services.inference.server import InferenceService, noise_seed
from tests.deploy import SHIPPED_CHECKPOINT


def _request(svc: InferenceService, request_id: int, episode: int, obs_step: int) -> PolicyRequest:
    rng = np.random.default_rng(0)
    obs = rng.uniform(0.0, 0.5, (svc.policy.n_obs_steps, svc.policy.obs_dim)).astype(np.float32)
    return PolicyRequest(
        request_id=request_id, episode=episode, obs_step=obs_step, obs=obs, deadline_step=obs_step + 10
    )


def test_the_same_step_of_the_same_episode_gets_the_same_noise():
    if not (SHIPPED_CHECKPOINT / "config.json").exists():
        pytest.skip("no shipped checkpoint in this checkout")
    svc = InferenceService(StackConfig(), {"checkpoint": str(SHIPPED_CHECKPOINT), "device": "cpu", "threads": 1})
    a = svc.answer(_request(svc, 7, episode=3, obs_step=40)).actions
    b = svc.answer(_request(svc, 8, episode=3, obs_step=40)).actions  # a later request id
    c = svc.answer(_request(svc, 7, episode=3, obs_step=41)).actions
    d = svc.answer(_request(svc, 7, episode=4, obs_step=40)).actions
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c) and not np.array_equal(a, d)
    seeds = {noise_seed(e, s) for e in range(200) for s in range(400)}
    assert len(seeds) == 200 * 400 and all(0 <= x < 1 << 63 for x in seeds)
