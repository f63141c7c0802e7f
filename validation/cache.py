"""Results already computed in one run, shared between its problems.

Problems that share candidates and plant sets (the two seed_cases problems differ only
in their disturbances) then pay once for what does not depend on the disturbances: the
closed-loop eigenvalues, the margins, the coefficient-quantisation analysis.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Hashable
from typing import Any

__all__ = ["RunCache"]


class RunCache:
    """A dictionary of results by a key that names everything each result depends on.

    Values are copied in and out, so a caller that edits what it got back cannot change
    what the next problem gets.
    """

    def __init__(self) -> None:
        self._store: dict[Hashable, Any] = {}
        self.hits = 0

    def get(self, key: Hashable) -> Any | None:
        if key not in self._store:
            return None
        self.hits += 1
        return copy.deepcopy(self._store[key])

    def put(self, key: Hashable, value: Any) -> None:
        self._store[key] = copy.deepcopy(value)

    def get_or_compute(self, key: Hashable, compute: Callable[[], Any]) -> Any:
        """The stored value for ``key``, or ``compute()`` stored under it."""
        value = self.get(key)
        if value is None:
            value = compute()
            self.put(key, value)
        return value
