"""Files the stages write: atomic writes (a reader never sees half a file), the temporary files a killed write
leaves, checksums, and clearing an output directory that holds only what its stage writes."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write to a temporary sibling, then rename: a reader (or a rerun after a crash) never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


TEMPORARY_PATTERNS = (".*.partial", ".*.tmp-*")
"""Names of files a stage writes before renaming them into place (`.<name>.partial`, atomic_write_bytes's
`.<name>.tmp-<pid>`): a process killed mid-write leaves one behind."""


def remove_temporary_files(*dirs: str | Path) -> list[Path]:
    """Delete the half-written files (TEMPORARY_PATTERNS) below `dirs`, as a resumed stage starts; returns them."""
    found = sorted(
        {p for d in dirs if Path(d).is_dir() for pattern in TEMPORARY_PATTERNS for p in Path(d).rglob(pattern)}
    )
    for path in found:
        if path.is_file() or path.is_symlink():
            path.unlink()
        else:
            shutil.rmtree(path)
    return found


def atomic_write_json(path: str | Path, doc: Any) -> Path:
    return atomic_write_bytes(path, (json.dumps(doc, indent=1, sort_keys=False) + "\n").encode())


def timings_path(out_dir: str | Path) -> Path:
    """Where a stage writes what differs on every run of the same work (wall times, bytes transferred): beside
    its output, not in it (outputs/shards -> outputs/shards_metrics.json). Inside the output they would change its
    hash when every file is byte-identical, and DVC would rerun every stage downstream."""
    out = Path(out_dir)
    return out.with_name(f"{out.name}_metrics.json")


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def clear_dir(path: str | Path, allowed: set[str], what: str) -> None:
    """Remove a stage's output directory, refusing when it holds anything the stage would not have written
    (a mistyped out_dir must never delete someone's data). Hidden temporary files are always allowed."""
    path = Path(path)
    if not path.exists():
        return
    foreign = sorted(p.name for p in path.iterdir() if p.name not in allowed and not p.name.startswith("."))
    if foreign:
        raise ValueError(
            f"{path}: refusing to clear the {what} directory: it holds {foreign[:5]}, which the stage "
            "does not write; choose another directory or empty it"
        )
    shutil.rmtree(path)


def absolute(path: str, base: Path) -> str:
    """`path` made absolute against `base` (URIs such as s3://... are kept)."""
    if "://" in path:
        return path
    p = Path(path).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())
