"""The drivers' shared check of a command (common.robot.check_action)."""

import numpy as np
import pytest

from common.robot import check_action

GOOD = np.array([0.5, 0.0, 0.3, 1, 0, 0, 0, 1, 0, 1.0])


def test_a_good_action_comes_back_as_a_float64_copy():
    a = check_action(GOOD.astype(np.float32))
    assert a.dtype == np.float64 and np.allclose(a, GOOD, atol=1e-7)
    src = GOOD.copy()
    out = check_action(src)
    out[0] = 9.0
    assert src[0] == 0.5  # the caller's array is never aliased


@pytest.mark.parametrize(
    "bad, match",
    [
        (GOOD[:9], "shape"),
        (np.where(np.arange(10) == 2, np.nan, GOOD), "non-finite"),
        (np.where(np.arange(10) == 0, np.inf, GOOD), "non-finite"),
        (np.concatenate([GOOD[:3], np.zeros(3), GOOD[6:]]), "rot6d"),
    ],
)
def test_bad_actions_are_refused_with_a_clear_error(bad, match):
    with pytest.raises(ValueError, match=match):
        check_action(bad)
