"""How ``convoy demo --agent-processes N`` splits the chain between its agents processes."""

from __future__ import annotations

import pytest
from convoy.agents.tools.demo import host_groups
from convoy.protocol.errors import ConfigError


def test_the_chain_is_split_into_contiguous_runs_as_even_as_can_be() -> None:
    assert host_groups(3, 2) == [range(0, 2), range(2, 3)]
    groups = host_groups(50, 3)
    assert [len(g) for g in groups] == [17, 17, 16]
    assert [i for g in groups for i in g] == list(range(50))  # every robot once, in chain order
    assert host_groups(4, 4) == [range(i, i + 1) for i in range(4)]


def test_no_hosts_is_one_process_per_robot() -> None:
    assert host_groups(5, 0) == []


def test_more_hosts_than_robots_is_refused_naming_both() -> None:
    with pytest.raises(ConfigError, match="--agent-processes 4: more processes than the 3 robots"):
        host_groups(3, 4)
