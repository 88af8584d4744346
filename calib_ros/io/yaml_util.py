"""Strict, safe YAML loading shared by every file reader of calib_ros.

``yaml.safe_load`` never constructs Python objects, but it silently keeps the last
of two duplicate keys; calibration files with duplicate keys are ambiguous, so the
loader here refuses them. Errors are :class:`InputError` subclasses naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from calib_ros.core.errors import InputError


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate mapping keys and aliases.

    Aliases (``*name``) are refused because nested ones expand exponentially (a 1 kB
    "billion laughs" file becomes 10^9 numbers when a matrix is read); none of our
    files needs them.
    """

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, f"alias *{event.anchor} is not allowed (write the values out)",
                event.start_mark)
        return super().compose_node(parent, index)


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_yaml_text(text: str, *, source: str = "<text>",
                   error: type[InputError] = InputError) -> Any:
    """Parse YAML safely; duplicate keys, aliases and Python object tags are errors."""
    try:
        return yaml.load(text, Loader=_StrictLoader)  # a SafeLoader subclass: no objects
    except yaml.YAMLError as err:
        msg = str(err).replace("\n", " ")
        raise error(f"{source}: invalid YAML ({msg}); fix or regenerate the file") from None


def load_yaml_file(path: str | Path, *, error: type[InputError] = InputError) -> Any:
    """Read and parse a YAML file (see :func:`load_yaml_text`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{p}: cannot read ({err})") from None
    return load_yaml_text(text, source=str(p), error=error)


__all__ = ["load_yaml_file", "load_yaml_text"]
