"""Progress bars on stderr for the long steps (tqdm); off with ``--quiet`` or when
stderr is not a terminal, so logs and the error-line contract stay clean."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

__all__ = ["steps"]

T = TypeVar("T")


def steps(items: Iterable[T], desc: str, *, enabled: bool, total: int | None = None) -> Iterator[T]:
    """``items`` with a progress bar labelled ``desc`` when ``enabled``."""
    on = enabled and sys.stderr.isatty()
    yield from tqdm(items, desc=desc, total=total, disable=not on, file=sys.stderr, leave=False,
                    dynamic_ncols=True, unit="step")
