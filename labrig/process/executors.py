"""The executors of :mod:`labrig.process`: where the frame tasks run.

* ``local``: a :class:`concurrent.futures.ProcessPoolExecutor` (spawned processes, each
  with its share of the cores' threads);
* ``dask``: a Dask cluster (``distributed.Client`` or a scheduler address);
* ``serial``: this process, one frame after the other (debugging, tests).

Each pool has ``submit(fn, *args)``, ``wait_any(futures) -> (done, rest)`` and
``shutdown(cancel)``; the Dask pool also ``capacity(workers)``.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from collections.abc import Callable
from typing import Any

import cv2
from threadpoolctl import threadpool_limits

from rigcore.errors import LabrigError

EXECUTORS = ("local", "dask", "serial")


class _SerialPool:
    """Runs each task when submitted, in this process (futures already done)."""

    def submit(self, fn: Callable, *args: Any) -> cf.Future:
        f: cf.Future = cf.Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to the caller through the future
            f.set_exception(e)
        return f

    @staticmethod
    def wait_any(futures: set) -> tuple[set, set]:
        return set(futures), set()

    def shutdown(self, cancel: bool = False) -> None:
        pass


_THREAD_LIMITS: list[Any] = []


def limit_threads(threads: int) -> None:
    """Cap OpenCV's and the BLAS libraries' threads in this process (a pool worker).

    A single worker's OpenCV and numpy already spread over the cores; ``workers``
    processes each doing so would fight over them, so each gets its share.
    """
    cv2.setNumThreads(int(threads))
    _THREAD_LIMITS.append(threadpool_limits(limits=int(threads)))  # kept: the cap stays


class _LocalPool:
    def __init__(self, workers: int) -> None:
        # spawn, not fork: the parent may run threads (progress bar, Dask) that a fork
        # would copy mid-lock; every task and factory is importable by name anyway
        share = max(1, (os.cpu_count() or 1) // workers)
        self._ex = cf.ProcessPoolExecutor(max_workers=workers,
                                          mp_context=multiprocessing.get_context("spawn"),
                                          initializer=limit_threads, initargs=(share,))

    def submit(self, fn: Callable, *args: Any) -> cf.Future:
        return self._ex.submit(fn, *args)

    @staticmethod
    def wait_any(futures: set) -> tuple[set, set]:
        done, rest = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
        return set(done), set(rest)

    def shutdown(self, cancel: bool = False) -> None:
        self._ex.shutdown(wait=True, cancel_futures=cancel)


class _DaskPool:
    def __init__(self, scheduler: Any) -> None:
        try:
            import distributed  # an optional extra (labrig[dask])
        except ImportError:
            raise LabrigError(
                "the dask executor needs dask.distributed: pip install 'labrig[dask]'") from None
        self._distributed = distributed
        if isinstance(scheduler, distributed.Client):
            self.client, self._own = scheduler, False
        elif scheduler is None:
            raise LabrigError("--executor dask needs --scheduler ADDRESS (tcp://host:8786)")
        else:
            try:
                self.client, self._own = distributed.Client(scheduler, timeout="10s"), True
            except (OSError, TimeoutError) as e:
                raise LabrigError(f"cannot reach the Dask scheduler at {scheduler}: {e}. Start "
                                  "it (dask scheduler) or check the address") from None

    def submit(self, fn: Callable, *args: Any) -> Any:
        return self.client.submit(fn, *args, pure=False)

    def capacity(self, workers: int) -> int:
        """Tasks the cluster runs at once (its threads), whatever ``--workers`` says."""
        try:
            return max(1, sum(self.client.nthreads().values()))
        except Exception:  # an old or odd scheduler: fall back to the local figure
            return workers

    def wait_any(self, futures: set) -> tuple[set, set]:
        res = self._distributed.wait(list(futures), return_when="FIRST_COMPLETED")
        return set(res.done), set(res.not_done)

    def shutdown(self, cancel: bool = False) -> None:
        if self._own:
            self.client.close()


def _make_pool(executor: str, workers: int, scheduler: Any) -> Any:
    if executor == "serial":
        return _SerialPool()
    if executor == "local":
        return _LocalPool(workers)
    if executor == "dask":
        return _DaskPool(scheduler)
    raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
