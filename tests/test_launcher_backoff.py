"""The launcher's restart backoff: configurable first wait, refused when it makes no sense."""

import io
import time

import pytest

from lago.launcher import Launcher, ProcSpec


def _spec():
    return ProcSpec(name="x", argv=["true"])


def test_a_crashed_process_restarts_after_min_backoff_then_doubles():
    # a real child that exits non-zero at once (argparse refuses the sub-command)
    la = Launcher([ProcSpec(name="x", argv=["no-such-command"])], min_backoff=2.0, max_backoff=10.0, out=io.StringIO())
    c = la.child("x")
    try:
        c.start()
        assert c.proc.wait(timeout=60) != 0
        t0 = time.monotonic()
        la.supervise_once()
        assert c.next_start - t0 == pytest.approx(2.0, abs=0.5)  # the first restart waits min_backoff
        assert c.backoff == 4.0  # and the next one twice that
    finally:
        la.shutdown()


@pytest.mark.parametrize("bad", [0.0, -1.0, 11.0])
def test_bad_min_backoff_is_refused(bad):
    with pytest.raises(ValueError, match="min_backoff"):
        Launcher([_spec()], min_backoff=bad, max_backoff=10.0)
