"""Dynamic batching: concurrent requests grouped into one forward pass (the cloud's slow model, the edge's fast
tier).

Requests wait in an asyncio queue; one batcher task takes the first, then keeps taking until the batch has
``max_size`` items or ``max_wait`` seconds have passed since the first, and runs the batch in a single
worker thread (never on the event loop). Each request gets its own output row and the batch's timings.
With ``max_size = 1`` it degrades to one request at a time, the "no batching" baseline.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from serving.errors import NotReady, Overloaded

__all__ = ["BatchResult", "DynamicBatcher"]


@dataclass(frozen=True, slots=True)
class BatchResult:
    output: NDArray[np.float32]
    queue_ms: float
    inference_ms: float
    batch_size: int


@dataclass
class _Item:
    x: NDArray[np.float32]
    enqueued: float
    future: asyncio.Future[BatchResult]


class DynamicBatcher:
    def __init__(self, infer: Callable[[NDArray[np.float32]], NDArray[np.float32]], *, max_size: int = 8,
                 max_wait: float = 0.002, queue_limit: int = 256) -> None:
        self._infer = infer
        self.max_size = max_size
        self.max_wait = max_wait
        self.queue_limit = queue_limit
        self._queue: asyncio.Queue[_Item] | None = None
        self._task: asyncio.Task[None] | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="infer")
        self.batches = 0
        self.items = 0
        self.last_batch_sizes: list[int] = []

    @property
    def depth(self) -> int:
        return 0 if self._queue is None else self._queue.qsize()

    def start(self) -> None:
        self._queue = asyncio.Queue()
        self._task = asyncio.create_task(self._run(), name="dynamic-batcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._queue is not None:
            while not self._queue.empty():
                item = self._queue.get_nowait()
                if not item.future.done():
                    item.future.set_exception(NotReady("service is shutting down"))
        self._pool.shutdown(wait=True)

    async def submit(self, x: NDArray[np.float32]) -> BatchResult:
        """Queue one preprocessed input ``(3, H, W)`` and wait for its output row."""
        if self._queue is None or self._task is None or self._task.done():
            raise NotReady("the batcher is not running")
        if self._queue.qsize() >= self.queue_limit:
            raise Overloaded(f"queue full ({self.queue_limit} requests waiting)")
        fut: asyncio.Future[BatchResult] = asyncio.get_running_loop().create_future()
        await self._queue.put(_Item(x, time.perf_counter(), fut))
        return await fut

    async def _run(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            first = await self._queue.get()
            batch = [first]
            deadline = first.enqueued + self.max_wait
            while len(batch) < self.max_size:
                timeout = deadline - time.perf_counter()
                if timeout <= 0:
                    # take whatever is already waiting, without waiting more
                    while len(batch) < self.max_size and not self._queue.empty():
                        batch.append(self._queue.get_nowait())
                    break
                try:
                    batch.append(await asyncio.wait_for(self._queue.get(), timeout))
                except TimeoutError:
                    break
            batch = [b for b in batch if not b.future.cancelled()]
            if not batch:
                continue
            start = time.perf_counter()
            x = np.stack([b.x for b in batch])
            try:
                y = await loop.run_in_executor(self._pool, self._infer, x)
            except Exception as exc:  # deliver the failure to every waiter, keep serving
                for b in batch:
                    if not b.future.done():
                        b.future.set_exception(exc)
                continue
            done = time.perf_counter()
            self.batches += 1
            self.items += len(batch)
            self.last_batch_sizes = (self.last_batch_sizes + [len(batch)])[-256:]
            for i, b in enumerate(batch):
                if not b.future.done():
                    b.future.set_result(BatchResult(y[i], 1e3 * (start - b.enqueued), 1e3 * (done - start), len(batch)))
