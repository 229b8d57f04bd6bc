"""Helpers shared by the hostile-input tests of the TOML file kinds (study, scenario)."""

from __future__ import annotations

import copy

import pytest

from runtime.errors import ConfigError


def refused(build, data, key=None) -> ConfigError:
    """The ConfigError ``build(data)`` raises; its key must be ``key`` when given."""
    with pytest.raises(ConfigError) as info:
        build(data)
    if key is not None:
        assert info.value.key == key, info.value
    return info.value


def leaves(node, prefix=()):
    """(path, value) of every entry; a quantity table ({value, unit}) is one entry and so
    are its value and unit; a list of tables is entered element by element, any other
    list is one entry."""
    if isinstance(node, dict):
        if prefix and set(node) == {"value", "unit"}:
            yield prefix, node
        for key, value in node.items():
            yield from leaves(value, prefix + (key,))
    elif isinstance(node, list) and node and all(isinstance(v, dict) for v in node):
        for i, value in enumerate(node):
            yield from leaves(value, prefix + (i,))
    else:
        yield prefix, node


def replaced(data, path, value):
    """A deep copy of ``data`` with the entry at ``path`` set to ``value``."""
    data = copy.deepcopy(data)
    node = data
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return data
