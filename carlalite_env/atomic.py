"""Atomic writes: build a file (or a folder) under a temporary name beside its target, then ``os.replace`` it.

A reader, or a run resumed after a kill, sees the old file or the whole new one, never half of one: the rename
within one folder is atomic on POSIX. Every writer of the repo goes through ``atomic_path``, so the temporary
names follow one pattern that ``is_temporary`` recognises (readers that list folders skip them).

No torch here: the env's core install has none (tests/carlalite_env/test_core_install.py);
``agents.encoders.atomic_torch_save`` is ``torch.save`` inside ``atomic_path``.
"""
from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from pathlib import Path
from typing import Any, Iterator

TEMP_MARK = ".tmp"


def is_temporary(path: str | os.PathLike) -> bool:
    """True for the name of a write in progress (or one a killed writer left), ours or an older writer's."""
    return TEMP_MARK in Path(path).name


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, fsync: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary path in ``path``'s folder (created with its parents); write a file or a folder
    there. On success it is ``os.replace``d onto ``path``; on an error (or a KeyboardInterrupt) it is removed and
    ``path`` keeps what it held. ``fsync=True`` forces a file's bytes to disk before the rename, so that even a
    power cut leaves the old file or the whole new one (stores whose index commits the data ask for it).

    The temporary name is hidden, unique per call and keeps ``path``'s suffix, so writers that pick the format
    by the suffix (``np.save`` adds ``.npy``, ``savefig`` reads ``.png``) write the same bytes. A killed process
    (SIGKILL, power cut) can leave one behind, which a glob on the suffix (``*.png``) or torchvision's ImageFolder
    would list: readers of such folders skip ``is_temporary`` names, or a resumed writer deletes them first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}-{secrets.token_hex(4)}{TEMP_MARK}{path.suffix}")
    try:
        yield tmp
        if fsync and tmp.is_file():
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False) -> Path:
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str, *, fsync: bool = False) -> Path:
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 1, fsync: bool = False, **dumps_kw) -> Path:
    """``json.dumps(obj, indent=indent, **dumps_kw)`` and a final newline, atomically."""
    return write_text(path, json.dumps(obj, indent=indent, **dumps_kw) + "\n", fsync=fsync)
