"""Strict, safe YAML loading: the one loader of every YAML file calib_ros reads.

Calibration files, bodies, world frames, truth.yaml, ``synth --config`` and a bag's
metadata.yaml all go through :func:`load_yaml_file` / :func:`load_yaml_text`:

- a safe loader (never constructs Python objects: ``!!python/...`` tags are refused);
- duplicate keys refused (``yaml.safe_load`` silently keeps the last one);
- aliases refused (``*name``: nested ones expand exponentially, a 1 kB "billion laughs"
  file becomes 10^9 numbers; none of our files needs them);
- at most :data:`MAX_YAML_BYTES` bytes, and only regular files (a FIFO would block).

Text without ``&`` or ``*`` (so without anchors or aliases) is parsed by libyaml's C
parser when PyYAML has it (about 10 times faster, which matters for a truth.yaml of
megabytes); any other text by the pure-Python parser, which refuses aliases as it meets
them. Both use the same duplicate-refusing constructor. Errors are
:class:`InputError` subclasses naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from calib_ros.core.errors import InputError
from calib_ros.io.paths import check_regular_file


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

_CBase = getattr(yaml, "CSafeLoader", None)


class _FastLoader(_CBase or yaml.SafeLoader):  # type: ignore[misc]  # base chosen at run time
    """libyaml's safe loader with the duplicate-refusing constructor (text without anchors)."""


_FastLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)

#: Largest YAML file or text read, bytes (a truth.yaml of a long synthetic bag is MBs).
MAX_YAML_BYTES = 256 * 2**20


def load_yaml_text(text: str, *, source: str = "<text>",
                   error: type[InputError] = InputError) -> Any:
    """Parse YAML safely; duplicate keys, aliases and Python object tags are errors."""
    if len(text) > MAX_YAML_BYTES:
        raise error(f"{source}: {len(text)} characters of YAML exceed the limit of "
                    f"{MAX_YAML_BYTES}; the file is not a calib_ros input")
    loader = _StrictLoader if ("&" in text or "*" in text) else _FastLoader
    try:
        return yaml.load(text, Loader=loader)  # SafeLoader subclasses: no objects
    except yaml.YAMLError as err:
        msg = str(err).replace("\n", " ")
        raise error(f"{source}: invalid YAML ({msg}); fix or regenerate the file") from None
    except RecursionError:
        raise error(f"{source}: invalid YAML (nested too deeply); fix or regenerate the "
                    "file") from None


def load_yaml_file(path: str | Path, *, error: type[InputError] = InputError) -> Any:
    """Read and parse a YAML file (see :func:`load_yaml_text`); regular files only."""
    return load_yaml_text(read_yaml_text(path, error=error), source=str(path), error=error)


def read_yaml_text(path: str | Path, *, error: type[InputError] = InputError) -> str:
    """The text of a YAML file, unparsed: a regular file within :data:`MAX_YAML_BYTES`.

    Raises:
        InputError (or ``error``): missing, not a regular file, too large or unreadable.
    """
    p = Path(path)
    if not p.exists():
        raise error(f"{p}: no such file")
    st = check_regular_file(p, what="YAML file", error=error)
    try:
        if st.st_size > MAX_YAML_BYTES:
            raise error(f"{p}: {st.st_size} bytes exceed the YAML size limit of "
                        f"{MAX_YAML_BYTES}; the file is not a calib_ros input")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{p}: cannot read ({err})") from None
    return text


__all__ = ["MAX_YAML_BYTES", "load_yaml_file", "load_yaml_text", "read_yaml_text"]
