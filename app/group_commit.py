"""Group commit: the writes of requests that arrive together, in one transaction.

A handler on the event loop hands its write over and awaits it; the first of a
group schedules one flush for the loop's next turn, so every request whose body
arrived in the same turn (several do, when the runtime thread has held the
interpreter for a few milliseconds) is stored by one transaction. Each still gets
its answer only once its write is committed. If the group's transaction fails,
each item is written again alone, so only the one at fault fails.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from typing import Generic, TypeVar

__all__ = ["GroupCommit"]

T = TypeVar("T")
R = TypeVar("R")


class GroupCommit(Generic[T, R]):
    """``await group(item)`` runs ``write(items)`` for the items handed over in
    one turn of the event loop and returns ``item``'s result (``write`` returns
    one per item, in order, or raises for them all)."""

    def __init__(self, write: Callable[[Sequence[T]], list[R]]) -> None:
        self._write = write
        self._pending: list[tuple[T, asyncio.Future[R]]] = []
        self.groups = 0  # groups flushed, and the items they held
        self.items = 0

    async def __call__(self, item: T) -> R:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[R] = loop.create_future()
        self._pending.append((item, fut))
        if len(self._pending) == 1:
            loop.call_soon(self._flush)
        return await fut

    def _flush(self) -> None:
        group, self._pending = self._pending, []
        self.groups += 1
        self.items += len(group)
        try:
            results = self._write([item for item, _ in group])
        except Exception as exc:
            if len(group) == 1:
                _fail(group[0][1], exc)
                return
            for item, fut in group:  # alone: only the one at fault fails
                try:
                    _answer(fut, self._write([item])[0])
                except Exception as one:
                    _fail(fut, one)
            return
        for (_, fut), result in zip(group, results, strict=True):
            _answer(fut, result)


# a handler that went away (cancelled) is left be: its write is done or refused
# all the same


def _answer(fut: asyncio.Future[R], result: R) -> None:
    if not fut.done():
        fut.set_result(result)


def _fail(fut: asyncio.Future[R], error: Exception) -> None:
    if not fut.done():
        fut.set_exception(error)
