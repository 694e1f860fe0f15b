"""The image request ``lago bench transport --images`` sends: a valid ``policy/request`` that
survives the codec, at the size its cameras and resolution imply."""

from __future__ import annotations

import numpy as np
import pytest

from common.codec import decode, encode
from common.messages import PolicyRequest
from lago.bench.transport import image_request, main


def test_image_request_roundtrips_at_its_size():
    msg = image_request(("ext0", "wrist"), 96)
    data = encode(msg)
    pixels = 2 * 2 * 96 * 96 * 3  # cameras x T_o x H x W x RGB
    assert pixels < len(data) < pixels + 2000  # raw uint8 on the wire, little header
    back = decode(data, PolicyRequest)
    assert set(back.images) == {"ext0", "wrist"}
    np.testing.assert_array_equal(back.images["wrist"], msg.images["wrist"])
    assert len(encode(image_request(("ext0",), 48))) < len(data) / 7


def test_image_size_out_of_range_is_refused(capsys):
    with pytest.raises(SystemExit):
        main(["--images", "ext0", "--image-size", "1000"])
    assert "--image-size" in capsys.readouterr().err
