"""The tick log alone: rows in, arrays out."""

from __future__ import annotations

import numpy as np

from common.exec_log import TickLog


def test_an_empty_log_has_empty_arrays_of_the_right_shapes():
    a = TickLog().arrays()
    assert a["cmd"].shape == (0, 10) and a["ee_pos"].shape == (0, 3)
    assert a["t"].dtype == np.float64 and a["step"].dtype == np.int64 and a["flags"].dtype == np.int64


def test_rows_become_arrays_and_the_last_can_be_retimed():
    lg = TickLog()
    for n in range(3):
        lg.append(0.01 * n, n / 10, 0, np.full(10, float(n)), np.full(3, -n, dtype=float), 4 if n else -1, 1 << n)
    lg.retime_last(0.025)
    a = lg.arrays()
    assert len(lg) == 3 and a["t"].tolist() == [0.0, 0.01, 0.025]
    assert a["cmd"][:, 0].tolist() == [0, 1, 2] and a["ee_pos"][:, 2].tolist() == [0, -1, -2]
    assert a["chunk"].tolist() == [-1, 4, 4] and a["flags"].tolist() == [1, 2, 4] and a["tau"][2] == 0.2
    a["cmd"][0, 0] = 9.0  # the arrays are copies
    assert lg.cmd[0][0] == 0.0
