"""The dynamic batcher: groups concurrent inputs, and refuses work past its queue limit with a retryable 503."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from serving.batcher import DynamicBatcher
from serving.errors import Overloaded

pytestmark = pytest.mark.anyio


async def test_concurrent_inputs_share_a_batch_and_get_their_own_rows():
    seen: list[int] = []

    def infer(x):
        seen.append(len(x))
        return x[:, 0, 0, :2].copy()  # each row's own marker

    b = DynamicBatcher(infer, max_size=8, max_wait=0.05)
    b.start()
    try:
        xs = [np.full((3, 2, 2), k, dtype=np.float32) for k in range(5)]
        out = await asyncio.gather(*(b.submit(x) for x in xs))
    finally:
        await b.stop()
    assert [float(r.output[0]) for r in out] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert max(seen) > 1 and sum(seen) == 5


async def test_past_the_queue_limit_submissions_are_refused_as_overloaded():
    gate = threading.Event()

    def infer(x):
        gate.wait(10)
        return np.zeros((len(x), 2), dtype=np.float32)

    b = DynamicBatcher(infer, max_size=1, max_wait=0.0, queue_limit=1)
    b.start()
    try:
        first = asyncio.create_task(b.submit(np.zeros((3, 2, 2), np.float32)))  # taken into the forward pass
        await asyncio.sleep(0.05)
        second = asyncio.create_task(b.submit(np.zeros((3, 2, 2), np.float32)))  # waits in the queue
        await asyncio.sleep(0.05)
        with pytest.raises(Overloaded) as e:
            await b.submit(np.zeros((3, 2, 2), np.float32))
        assert e.value.status == 503 and e.value.headers == {"Retry-After": "1"}
        gate.set()
        await asyncio.gather(first, second)
    finally:
        gate.set()
        await b.stop()
