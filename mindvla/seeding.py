"""Seeds that are the same on every run, process and machine (a SHA-256, never Python's ``hash()``)."""

from __future__ import annotations

import hashlib
from typing import Any


def stable_seed(*parts: Any) -> int:
    """A 31-bit seed from a SHA-256 of ``parts`` (same on every run, process and machine)."""
    digest = hashlib.sha256("\x1f".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:4], "big") & 0x7FFFFFFF
