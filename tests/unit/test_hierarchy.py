import pytest

from fleet.core.hierarchy import Hierarchy, Label, LevelShape


def test_example1_is_nine_robots_with_the_papers_labels() -> None:
    h = Hierarchy([LevelShape(2), LevelShape(3)])
    assert len(h) == 9  # m(n+1) + the leader, NOTES.md
    assert [str(r.label) for r in h.robots] == [
        "0/0/0",
        "1/0/1",
        "1/0/2",
        "2/1/1",
        "2/1/2",
        "2/1/3",
        "2/2/1",
        "2/2/2",
        "2/2/3",
    ]
    assert h.parent(5).number == 1 and h.parent(6).number == 2
    assert [r.number for r in h.children(2)] == [6, 7, 8]
    assert [r.number for r in h.ancestors(8)] == [2, 0]


def test_trees_inside_a_level_keep_the_labels() -> None:
    # A chain-and-fork under each sub-leader: 1 under the sub-leader, 2 and 3 under 1.
    h = Hierarchy([LevelShape(2), LevelShape(3, (0, 1, 1))])
    assert h.by_label(Label(2, 1, 1)).reference == 1
    assert h.by_label(Label(2, 1, 2)).reference == 3
    assert h.by_label(Label(2, 2, 3)).reference == 6
    assert h.by_label(Label(2, 2, 3)).group_root == 2


def test_five_levels_of_different_widths() -> None:
    h = Hierarchy([LevelShape(2), LevelShape(1), LevelShape(3), LevelShape(1), LevelShape(2)])
    assert len(h) == 1 + 2 + 2 + 6 + 6 + 12
    for robot in h.robots[1:]:
        assert h.parent(robot.number).label.level in (robot.label.level, robot.label.level - 1)


@pytest.mark.parametrize("parents", [(1, 0), (0, 2), (0,)])
def test_parents_must_form_a_tree_in_order(parents: tuple[int, ...]) -> None:
    with pytest.raises(ValueError):
        LevelShape(2, parents)


def test_labels_parse_and_refuse_garbage() -> None:
    assert Label.parse("2/1/3") == Label(2, 1, 3)
    for bad in ("2/1", "a/b/c", "1/-1/2", ""):
        with pytest.raises(ValueError):
            Label.parse(bad)
