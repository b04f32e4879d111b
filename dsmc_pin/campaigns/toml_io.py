"""A tiny TOML writer for scenario and campaign specs (the reader is :mod:`tomllib`).

The specs are plain data: tables, arrays of numbers, strings, booleans or tables, and
nested arrays.  :func:`dumps` writes them so that ``tomllib.loads(dumps(d)) == d``
(the tests check the round trip); ``tomli_w`` is not a dependency.  ``None`` has no
TOML spelling and is refused.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any, Mapping

__all__ = ["dumps", "dump"]

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    if not isinstance(k, str):
        raise TypeError(f"TOML keys must be strings, got {k!r}")
    return k if _BARE.match(k) else _string(k)


def _string(s: str) -> str:
    # JSON's escapes are TOML basic-string escapes; TOML also forbids a raw DEL.
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007F")


def _scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if hasattr(v, "item") and not isinstance(v, (list, tuple, dict, str)):  # numpy scalar
        v = v.item()
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        r = repr(v)
        return r if any(c in r for c in ".eE") else r + ".0"
    if isinstance(v, str):
        return _string(v)
    if v is None:
        raise TypeError("TOML has no null: drop the key instead of setting it to None")
    raise TypeError(f"cannot write {type(v).__name__} {v!r} as TOML")


def _inline(v: Any) -> str:
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_inline(x)}" for k, x in v.items()) + " }" if v else "{}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_inline(x) for x in v) + "]"
    return _scalar(v)


def _is_table_array(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def _table(lines: list[str], path: list[str], table: Mapping, header: str | None) -> None:
    if header is not None:
        if lines:
            lines.append("")
        lines.append(header)
    subtables, arrays = [], []
    for k, v in table.items():
        if isinstance(v, Mapping):
            subtables.append((k, v))
        elif _is_table_array(v):
            arrays.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_inline(v)}")
    for k, v in subtables:
        p = path + [_key(k)]
        _table(lines, p, v, "[" + ".".join(p) + "]")
    for k, items in arrays:
        p = path + [_key(k)]
        for item in items:
            _table(lines, p, item, "[[" + ".".join(p) + "]]")


def dumps(data: Mapping) -> str:
    """``data`` (a dict of plain values) as a TOML document."""
    if not isinstance(data, Mapping):
        raise TypeError(f"a TOML document is a table, got {type(data).__name__}")
    lines: list[str] = []
    _table(lines, [], data, None)
    return "\n".join(lines) + "\n"


def dump(data: Mapping, path) -> None:
    """Write ``dumps(data)`` to ``path`` (UTF-8)."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(dumps(data))
