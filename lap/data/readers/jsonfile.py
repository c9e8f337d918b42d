"""JSON metadata files read with bounds: valid UTF-8, no lone surrogates, nesting at most MAX_DEPTH deep.

Dataset metadata (info.json, episodes.jsonl, tasks.jsonl, TFDS features.json) is a few levels deep; a
document nested thousands of levels deep would end in a RecursionError (in the parser or in the readers'
own walks), and a `"\\ud800"` escape in a task would end in a UnicodeEncodeError far from the file. Both
are a DatasetError naming the file (and line) here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lap.data.errors import DatasetError

MAX_DEPTH = 64
"""Deepest nesting of arrays and objects accepted in a metadata document (LeRobot's and TFDS's are < 10)."""
TOO_DEEP = f"nested deeper than {MAX_DEPTH} levels, expected a flat metadata document"


def _check_tree(doc: Any, where: str) -> None:
    """Depth and strings of a parsed document, walked without recursion."""
    stack: list[tuple[Any, int, str]] = [(doc, 0, "")]
    while stack:
        node, depth, path = stack.pop()
        if isinstance(node, str):
            _check_text(node, f"{where}{path or ' (top level)'}")
            continue
        if not isinstance(node, dict | list):
            continue
        if depth >= MAX_DEPTH:
            raise DatasetError(f"{where}{path}: {TOO_DEEP}")
        items = node.items() if isinstance(node, dict) else enumerate(node)
        for key, child in items:
            if isinstance(key, str):
                _check_text(key, f"{where}{path}: a key")
            stack.append((child, depth + 1, f"{path}.{key}" if isinstance(key, str) else f"{path}[{key}]"))


def _check_text(text: str, where: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise DatasetError(f"{where}: not valid Unicode text ({exc.reason} at {exc.start}), expected UTF-8") from None


def parse_json(data: bytes, where: str) -> Any:
    """A JSON document from bytes; `where` (a file, or "file: line n") starts every error message."""
    try:
        doc = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{where}: not valid JSON: {exc}") from None
    except RecursionError:
        raise DatasetError(f"{where}: {TOO_DEEP}") from None
    _check_tree(doc, where)
    return doc


def read_json(path: Path) -> Any:
    """The JSON document in `path` (DatasetError when it does not decode or is nested too deep)."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from None
    return parse_json(data, str(path))
