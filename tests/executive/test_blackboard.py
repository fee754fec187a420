"""The blackboard: declared keys, declared access, an activity stream."""

from __future__ import annotations

import pytest

from executive.blackboard import Blackboard, BlackboardError


def test_reading_an_undeclared_key_raises_with_the_nearest_names() -> None:
    board = Blackboard({"grasp_offset": 0.003})
    with pytest.raises(BlackboardError, match="did you mean 'grasp_offset'"):
        board.read("grasp_ofset")


def test_a_client_may_only_touch_what_it_declared() -> None:
    board = Blackboard({"separated": False, "round": 0})
    client = board.client("dissect", reads=["round"], writes=["separated"])
    assert client.read("round") == 0
    client.write("separated", True)
    with pytest.raises(BlackboardError, match="did not declare write access to 'round'"):
        client.write("round", 1)
    assert board.read("round") == 0  # the refused write changed nothing


def test_every_write_is_kept_with_its_client_and_time() -> None:
    now = [1.5]
    board = Blackboard({"separated": False}, clock=lambda: now[0])
    board.write("separated", True, "dissect")
    (activity,) = board.activity
    assert (activity.key, activity.client, activity.value, activity.stamp) == (
        "separated", "dissect", True, 1.5)
