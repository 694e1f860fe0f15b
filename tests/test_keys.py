"""Key expressions: concrete topic keys refuse wildcards; patterns allow whole-chunk ones only."""

from __future__ import annotations

import pytest
import zenoh

from common.keys import alive_pattern, telemetry_key, telemetry_pattern, topic_key, topic_pattern


def test_concrete_keys_still_refuse_wildcards():
    assert topic_key("r1", "chunk/policy") == "lago/r1/chunk/policy"
    for bad in ("telemetry/*", "telemetry/**", "a/$*", "a?", "a#", "/a", "a/", ""):
        with pytest.raises(ValueError, match="bad topic name"):
            topic_key("r1", bad)


def test_patterns():
    assert telemetry_pattern("r1") == "lago/r1/telemetry/*"
    assert alive_pattern() == "lago/*/alive/*"
    assert topic_pattern("r1", "chunk/**") == "lago/r1/chunk/**"
    for bad in ("tele*/x", "telemetry/$*", "a//b", "", "**/**", "a/b?", "x" * 65):
        with pytest.raises(ValueError, match="bad topic pattern"):
            topic_pattern("r1", bad)
    with pytest.raises(ValueError, match="robot id"):
        topic_pattern("r/1", "telemetry/*")


def test_patterns_are_valid_key_expressions_matching_their_keys():
    pat = zenoh.KeyExpr(telemetry_pattern("r1"))
    assert pat.intersects(zenoh.KeyExpr(telemetry_key("r1", "planner")))
    assert not pat.intersects(zenoh.KeyExpr(telemetry_key("r2", "planner")))
    assert not pat.intersects(zenoh.KeyExpr(topic_key("r1", "chunk/policy")))
    assert zenoh.KeyExpr(alive_pattern()).intersects(zenoh.KeyExpr("lago/r9/alive/refiner"))
