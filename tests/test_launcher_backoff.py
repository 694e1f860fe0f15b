"""The launcher's restart backoff: configurable first wait, refused when it makes no sense."""

import pytest

from lago.launcher import Launcher, ProcSpec


def _spec():
    return ProcSpec(name="x", argv=["true"])


def test_min_backoff_sets_the_first_restart_wait():
    la = Launcher([_spec()], min_backoff=2.0)
    assert la.child("x").backoff == 2.0 and la.min_backoff == 2.0


@pytest.mark.parametrize("bad", [0.0, -1.0, 11.0])
def test_bad_min_backoff_is_refused(bad):
    with pytest.raises(ValueError, match="min_backoff"):
        Launcher([_spec()], min_backoff=bad, max_backoff=10.0)
