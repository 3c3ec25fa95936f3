"""``progress_bar``: a tqdm bar where tqdm is installed, else a no-op stand-in with the same calls.

tqdm comes with the ``train`` extra; the env, the autopilot and the Leaderboard runner need only the core set
(tests/carlalite_env/test_core_install.py), so every long loop asks for its bar here instead of importing tqdm.
"""
from __future__ import annotations

from typing import Any, Iterable, Optional


class NullProgress:
    """What ``progress_bar`` returns without tqdm: iterates over its iterable unchanged and ignores the bar calls.

    It has no ``write``: callers that print beside a bar use ``getattr(bar, "write", print)``."""

    def __init__(self, iterable: Optional[Iterable] = None):
        self.iterable = iterable

    def __iter__(self):
        return iter(self.iterable if self.iterable is not None else ())

    def __enter__(self) -> "NullProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass


def progress_bar(iterable: Optional[Iterable] = None, **tqdm_kwargs: Any):
    """``tqdm(iterable, **tqdm_kwargs)``, or a ``NullProgress`` over ``iterable`` where tqdm is not installed."""
    try:
        from tqdm import tqdm
    except ImportError:
        return NullProgress(iterable)
    return tqdm(iterable, **tqdm_kwargs)
