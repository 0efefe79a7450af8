"""Key builders produce the documented keys and parse_key inverts them."""

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bus import keys

ids = st.from_regex(keys.ID_PATTERN, fullmatch=True)


def test_builders_produce_documented_keys():
    assert keys.tick_key("r1") == "roombots/r1/world/tick"
    assert keys.setpoints_key("r1", "m_1") == "roombots/r1/module/m_1/setpoints"
    assert keys.clock_link_key("r1", "a", "b") == "roombots/r1/link/a/b/clock"
    assert keys.clock_links_into("r1", "b") == "roombots/r1/link/*/b/clock"
    assert keys.reward_key("r1") == "roombots/r1/reward"
    assert keys.control_key("r1") == "roombots/r1/control"
    assert keys.neighbours_key("r1", "m") == "roombots/r1/world/neighbours/m"
    assert keys.receipt_key("r1") == "roombots/r1/launcher/receipt"
    assert keys.liveliness_key("r1", "module", "m") == "roombots/r1/alive/module/m"
    assert keys.liveliness_prefix("r1", "world") == "roombots/r1/alive/world/*"
    assert keys.robot_wildcard("r1") == "roombots/r1/**"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a b", "x" * 65, "é", None, 3])
def test_bad_ids_are_rejected_naming_the_value(bad):
    with pytest.raises(ValueError, match="robot") as info:
        keys.tick_key(bad)
    assert repr(bad) in str(info.value)
    with pytest.raises(ValueError, match="module"):
        keys.setpoints_key("r", bad)
    with pytest.raises(ValueError, match="sender"):
        keys.clock_link_key("r", bad, "b")


def test_unknown_role_is_rejected():
    with pytest.raises(ValueError, match="'router'"):
        keys.liveliness_key("r", "router", "x")
    with pytest.raises(ValueError, match="'router'"):
        keys.liveliness_prefix("r", "router")


@given(robot=ids, a=ids, b=ids, role=st.sampled_from(keys.ROLES))
def test_parse_key_inverts_every_builder(robot, a, b, role):
    P = keys.ParsedKey
    assert keys.parse_key(keys.tick_key(robot)) == P(robot, "tick")
    assert keys.parse_key(keys.setpoints_key(robot, a)) == P(robot, "setpoints", module=a)
    assert keys.parse_key(keys.clock_link_key(robot, a, b)) == P(
        robot, "clock", sender=a, receiver=b
    )
    assert keys.parse_key(keys.reward_key(robot)) == P(robot, "reward")
    assert keys.parse_key(keys.control_key(robot)) == P(robot, "control")
    assert keys.parse_key(keys.neighbours_key(robot, a)) == P(robot, "neighbours", module=a)
    assert keys.parse_key(keys.receipt_key(robot)) == P(robot, "receipt")
    assert keys.parse_key(keys.liveliness_key(robot, role, a)) == P(
        robot, "alive", role=role, ident=a
    )


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "roombots",
        "roombots/r",
        "other/r/world/tick",
        "roombots/r/world/tock",
        "roombots/r/world/tick/extra",
        "roombots/r/link/a/b",
        "roombots/r/link/*/b/clock",
        "roombots/r/alive/router/x",
        "roombots/r/**",
        "roombots//reward",
        None,
    ],
)
def test_parse_key_rejects_other_shapes(bad):
    with pytest.raises(ValueError, match="not a roombots key"):
        keys.parse_key(bad)
