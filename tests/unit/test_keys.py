"""Every key and wildcard of the contract, built and parsed back by `fleet.contract.keys`."""

from __future__ import annotations

import pytest
import zenoh

from fleet.contract.keys import ROBOT_KINDS, Keys, ParsedKey, fleet_of, parse_key
from fleet.core.hierarchy import Label

KEYS = Keys("example1")
ROBOT = Label(2, 1, 3)


def test_each_robot_key_is_its_family_then_its_label() -> None:
    assert KEYS.prefix == "fleet/example1"
    assert KEYS.pose(ROBOT) == "fleet/example1/pose/2/1/3"
    assert KEYS.reference(ROBOT) == "fleet/example1/reference/2/1/3"
    assert KEYS.alive(ROBOT) == "fleet/example1/alive/2/1/3"
    assert KEYS.status(ROBOT) == "fleet/example1/status/2/1/3"
    assert KEYS.teleop(ROBOT) == "fleet/example1/teleop/2/1/3"
    assert KEYS.trace(ROBOT) == "fleet/example1/trace/2/1/3"
    for kind in ROBOT_KINDS:
        assert KEYS.robot(kind, ROBOT) == f"fleet/example1/{kind}/2/1/3"


def test_the_fleet_keys() -> None:
    assert KEYS.formation(2) == "fleet/example1/formation/2"
    assert KEYS.mission == "fleet/example1/mission"
    assert KEYS.tool("view") == "fleet/example1/tools/view"
    assert KEYS.recorder == "fleet/example1/tools/record"


def test_the_wildcards() -> None:
    assert KEYS.every("pose") == "fleet/example1/pose/**"
    assert KEYS.every("alive") == "fleet/example1/alive/**"
    assert KEYS.every_formation == "fleet/example1/formation/*"
    assert KEYS.every_tool == "fleet/example1/tools/**"
    assert KEYS.everything == "fleet/example1/**"


def test_each_wildcard_matches_what_it_names_and_nothing_else() -> None:
    """Checked by zenoh's own key-expression algebra, so a wildcard means what zenoh will do."""
    expected = [
        (KEYS.every("pose"), KEYS.pose(ROBOT), KEYS.reference(ROBOT)),
        (KEYS.every("alive"), KEYS.alive(ROBOT), KEYS.status(ROBOT)),
        (KEYS.every_formation, KEYS.formation(1), KEYS.mission),
        (KEYS.every_tool, KEYS.recorder, KEYS.formation(1)),
        (KEYS.everything, KEYS.trace(ROBOT), Keys("other").pose(ROBOT)),
    ]
    for wildcard, member, stranger in expected:
        assert zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(member)), (wildcard, member)
        assert not zenoh.KeyExpr(wildcard).intersects(zenoh.KeyExpr(stranger)), (wildcard, stranger)


@pytest.mark.parametrize("kind", ROBOT_KINDS)
def test_a_robot_key_parses_back_to_its_kind_and_label(kind: str) -> None:
    key = KEYS.robot(kind, ROBOT)  # type: ignore[arg-type]
    assert KEYS.parse(key) == ParsedKey("example1", kind, label=ROBOT)
    assert parse_key(key) == ParsedKey("example1", kind, label=ROBOT)
    assert KEYS.label_of(key) == ROBOT


def test_the_fleet_keys_parse_back() -> None:
    assert KEYS.parse(KEYS.formation(3)) == ParsedKey("example1", "formation", level=3)
    assert KEYS.parse(KEYS.mission) == ParsedKey("example1", "mission")
    assert KEYS.parse(KEYS.recorder) == ParsedKey("example1", "tools")


@pytest.mark.parametrize(
    "key",
    [
        "",
        "fleet",
        "fleet/example1",
        "fleet//pose/2/1/3",
        "robots/example1/pose/2/1/3",
        "fleet/example1/pose/2/1",
        "fleet/example1/pose/2/1/3/4",
        "fleet/example1/pose/2/one/3",
        "fleet/example1/pose/-2/1/3",
        "fleet/example1/pose/**",
        "fleet/example1/velocity/2/1/3",
        "fleet/example1/formation",
        "fleet/example1/formation/x",
        "fleet/example1/formation/*",
        "fleet/example1/formation/1/2",
        "fleet/example1/mission/now",
        "fleet/example1/tools",
        "fleet/example1/tools/",
        "fleet/example1/tools/a/b",
    ],
)
def test_malformed_keys_are_refused(key: str) -> None:
    assert parse_key(key) is None
    assert KEYS.parse(key) is None
    with pytest.raises(ValueError, match="not a per-robot key"):
        KEYS.label_of(key)


def test_another_fleets_keys_are_not_this_fleets() -> None:
    other = Keys("example2")
    assert parse_key(other.pose(ROBOT)) == ParsedKey("example2", "pose", label=ROBOT)
    assert KEYS.parse(other.pose(ROBOT)) is None
    assert KEYS.parse(other.formation(1)) is None
    assert KEYS.parse("fleet/example10/pose/2/1/3") is None
    with pytest.raises(ValueError, match="fleet example1"):
        KEYS.label_of(other.pose(ROBOT))


def test_the_fleet_of_any_fleet_key_even_of_a_family_unknown_here() -> None:
    assert fleet_of(KEYS.pose(ROBOT)) == "example1"
    assert fleet_of("fleet/example2/newthing/0/0/0") == "example2"
    assert fleet_of("fleet/example2") is None and fleet_of("robots/x/pose/0/0/0") is None


def test_a_cell_key_carries_its_cell_and_robot_and_its_payload_is_a_pose() -> None:
    from fleet.contract.wire import Pose, model_for_key

    key = KEYS.cell(ROBOT, -3, 12)
    assert key == "fleet/example1/cell/-3/12/2/1/3"
    assert KEYS.parse(key) == ParsedKey("example1", "cell", label=ROBOT, cell=(-3, 12))
    assert KEYS.label_of(key) == ROBOT
    assert KEYS.every_in_cell(-3, 12) == "fleet/example1/cell/-3/12/**"
    assert KEYS.every_cell == "fleet/example1/cell/**"
    assert model_for_key(key) is Pose
    for bad in [
        "cell/1/2/2/1",
        "cell/a/2/2/1/3",
        "cell/1/-/2/1/3",
        "cell/1/2/x/1/3",
        "cell/1/2/2/1/3/4",
        "cell/٣/2/2/1/3",
    ]:
        assert parse_key(f"fleet/example1/{bad}") is None, bad
