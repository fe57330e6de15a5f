"""YAML files read with their lines kept, so that a message about a value can name its line."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import yaml

from capture_service.errors import ConfigError

__all__ = ["line_of", "load_with_lines", "where"]


def load_with_lines(text: str, source: str) -> tuple[Any, yaml.Node | None]:
    """The document in `text` and its node tree (for `line_of`); YAML that does not parse
    raises one ConfigError naming `source`, the line and the problem."""
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        at = f"{source}:{mark.line + 1}" if mark else source
        msg = f"{at}: invalid YAML: {exc.problem or exc}"
        if exc.context and exc.context_mark and exc.context_mark is not mark:
            msg += f" ({exc.context} at line {exc.context_mark.line + 1})"
        raise ConfigError(msg) from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: invalid YAML: {exc}") from None
    return data, root


def where(source: str, root: yaml.Node | None, loc: Sequence[int | str]) -> str:
    """`source:line` of the value at `loc` (or of its deepest existing parent), or `source`."""
    line = line_of(root, loc)
    return f"{source}:{line}" if line else source


def line_of(root: yaml.Node | None, loc: Sequence[int | str]) -> int | None:
    """1-based line of the YAML node at `loc`, or of its deepest existing parent."""
    node = root
    line = node.start_mark.line + 1 if node is not None else None
    for part in loc:
        if isinstance(node, yaml.MappingNode):
            for key_node, value_node in node.value:
                if key_node.value == str(part):
                    # an unknown key is reported at the key itself
                    line = key_node.start_mark.line + 1
                    node = value_node
                    break
            else:
                return line
        elif (
            isinstance(node, yaml.SequenceNode) and isinstance(part, int) and part < len(node.value)
        ):
            node = node.value[part]
            line = node.start_mark.line + 1
        else:
            return line
    return line
