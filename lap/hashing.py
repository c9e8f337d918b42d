"""Stable hashes: draws that depend only on what they are about (blake2b, the same on every run and machine),
and the fingerprint of the configuration sections an output was made with."""

from __future__ import annotations

import hashlib
import json
from typing import Any


def stable_unit(*parts: object) -> float:
    """A uniform number in [0, 1) that depends only on `parts` (blake2b, stable across runs and machines)."""
    digest = hashlib.blake2b("\x1f".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2.0**64


def stable_u64(*parts: object) -> int:
    digest = hashlib.blake2b("\x1f".join(map(str, parts)).encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little")


def config_fingerprint(*sections: Any) -> str:
    """sha256 of the sections' JSON dumps: what a stage's outputs were made with."""
    text = json.dumps([s.model_dump(mode="json") if hasattr(s, "model_dump") else s for s in sections], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()
