"""``file_sha256``: the hex sha256 of a file's bytes, the one digest that names shipped and cached files.

Cards, provenance files, feature caches and episode logs all name a file by it, so a value written by one of them
can be checked by any other. It reads in 1 MiB chunks, so a large checkpoint is never held in memory whole.
"""
from __future__ import annotations

import hashlib
import os

CHUNK_BYTES = 1 << 20  # [bytes] read size


def file_sha256(path: str | os.PathLike) -> str:
    """The hex sha256 of the file at ``path`` (the same value as ``sha256sum PATH``)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(CHUNK_BYTES), b""):
            h.update(chunk)
    return h.hexdigest()
