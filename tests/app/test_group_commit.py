"""Group commit (``app.group_commit``): the tasks of requests that arrive together
stored in one transaction, each answered only once its own are stored."""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.api import create_app
from app.db import EventRow, TaskRow
from app.errors import Conflict
from app.group_commit import GroupCommit
from app.schemas import TaskIn
from tests.app.conftest import make_settings

SINGLE = {"pickup": {"x": 46.0, "y": 2.0}, "dropoff": {"x": 22.43, "y": 13.1}}


def test_items_handed_over_in_one_turn_share_one_write() -> None:
    """Five awaited together: one write of all five, each its own result."""
    writes: list[list[int]] = []

    def write(items: Sequence[int]) -> list[int]:
        writes.append(list(items))
        return [10 * i for i in items]

    group: GroupCommit[int, int] = GroupCommit(write)

    async def main() -> list[int]:
        return list(await asyncio.gather(*(group(i) for i in range(5))))

    assert asyncio.run(main()) == [0, 10, 20, 30, 40]
    assert writes == [[0, 1, 2, 3, 4]]
    assert (group.groups, group.items) == (1, 5)


def test_a_failing_group_is_written_again_item_by_item() -> None:
    """One bad item fails the group's write; each is then written alone, so only
    the bad one fails, with its own error."""
    writes: list[list[int]] = []

    def write(items: Sequence[int]) -> list[int]:
        writes.append(list(items))
        if 2 in items:
            raise ValueError("item 2 is bad")
        return list(items)

    group: GroupCommit[int, int] = GroupCommit(write)

    async def main() -> list[Any]:
        return list(
            await asyncio.gather(*(group(i) for i in range(4)), return_exceptions=True)
        )

    out = asyncio.run(main())
    assert out[:2] == [0, 1] and out[3] == 3
    assert isinstance(out[2], ValueError)
    assert writes == [[0, 1, 2, 3], [0], [1], [2], [3]]


def test_requests_together_store_their_tasks_in_one_transaction(db_url: str) -> None:
    """Concurrent submits on the event loop: one transaction for all, every task
    and its event stored; a reused Idempotency-Key with another body among them
    is a Conflict and stores nothing, and the rest are stored all the same."""
    app = create_app(make_settings(db_url), threaded=False)
    with TestClient(app):
        service = app.state.service
        metrics = app.state.metrics
        first, _ = service.submit(TaskIn(**SINGLE), "taken")
        writes0 = metrics.task_writes._value.get()

        async def main(bodies: list[tuple[dict[str, Any], str]]) -> list[Any]:
            return list(
                await asyncio.gather(
                    *(service.submit_async(TaskIn(**b), k) for b, k in bodies),
                    return_exceptions=True,
                )
            )

        good = [({**SINGLE, "priority": p}, f"k{p}") for p in (1, 2, 3)]
        out = asyncio.run(main(good))
        assert [replayed for _, replayed in out] == [False] * 3
        assert metrics.task_writes._value.get() - writes0 == 1  # one transaction
        made = [t.id for t, _ in out]

        # a replay, a reused key with another body, a new task: one group
        mixed = [good[0], ({**SINGLE, "priority": 9}, "taken"), (SINGLE, "k4")]
        again = asyncio.run(main(mixed))
        assert again[0][1] is True and again[0][0].id == made[0]
        assert isinstance(again[1], Conflict)
        assert again[2][1] is False

        with app.state.engine.connect() as conn:
            ids = set(conn.scalars(select(TaskRow.id)))
            created = conn.scalar(
                select(func.count())
                .select_from(EventRow)
                .where(EventRow.kind == "created")
            )
        assert ids == {first.id, *made, again[2][0].id}
        assert created == 5
        assert app.state.runtime.open_tasks == 5


@pytest.mark.parametrize("n", [1, 3])
def test_a_refused_task_in_a_group_holds_no_place_in_the_backlog(
    db_url: str, n: int
) -> None:
    """An item whose write fails is no longer counted open, grouped or alone."""
    app = create_app(make_settings(db_url), threaded=False)
    with TestClient(app):
        service = app.state.service
        service.submit(TaskIn(**SINGLE), "taken")

        async def main() -> list[Any]:
            bodies = [({**SINGLE, "priority": 50 + i}, f"n{i}") for i in range(n - 1)]
            bodies.append(({**SINGLE, "priority": 7}, "taken"))
            return list(
                await asyncio.gather(
                    *(service.submit_async(TaskIn(**b), k) for b, k in bodies),
                    return_exceptions=True,
                )
            )

        out = asyncio.run(main())
        assert isinstance(out[-1], Conflict)
        assert app.state.runtime.open_tasks == n
