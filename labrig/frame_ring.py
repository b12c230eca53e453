"""The latest frames' pixels, shared by the acquisition with the live worker.

The acquisition writes each frame's image to the session (a lossless PNG) and then offers
the frame to the live worker (:mod:`labrig.live`), which used to read the PNG back: about
40 ms of decoding per frame on a 1080p colour image, on the cores the initializers need
(``bench/live.py``). The acquisition also copies the pixels it has just written into a
ring of shared-memory slots (frame ``i`` in slot ``i % slots``); the worker takes them
from there, and reads the session's file only for a frame the ring no longer holds (or
never held). The pixels are the same either way (the PNG is lossless), so the results
are those of ``labrig process``.

Never in the way of the recording: :meth:`FrameRing.put` does not wait for the lock (a
reader holding it means the frame is skipped, and read from its file later) and copies
one image (a few milliseconds for 6 MB). Bounded: ``slots`` images of at most
``slot_bytes`` each, in ``/dev/shm`` (POSIX shared memory), freed by :meth:`close` in
the process that made the ring, or by Python's resource tracker if that process dies.
"""

from __future__ import annotations

import contextlib
import multiprocessing
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sessions.images import check_image

__all__ = ["FrameRing", "RingHandle"]

_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))
_HDR = 6  # int64 per slot: frame index (-1 none), dtype code, ndim, rows, cols, channels


@dataclass(frozen=True)
class RingHandle:
    """What another process needs to open the ring (picklable across a spawn)."""

    name: str
    slots: int
    slot_bytes: int
    lock: Any


class FrameRing:
    """``slots`` shared slots of ``slot_bytes`` for the images of the latest frames.

    Make it with :meth:`create` (the acquisition), open it elsewhere with
    :meth:`attach` and its :attr:`handle`. Images are uint8 or uint16, (H, W) or
    (H, W, C), as :func:`sessions.images.check_image` accepts them.
    """

    def __init__(self, shm: shared_memory.SharedMemory, handle: RingHandle, owner: bool) -> None:
        self._shm = shm
        self.handle = handle
        self._owner = owner
        n = handle.slots
        self._hdr = np.ndarray((n, _HDR), np.int64, buffer=shm.buf)
        self._data = np.ndarray((n, handle.slot_bytes), np.uint8, buffer=shm.buf,
                                offset=n * _HDR * 8)
        self.closed = False
        self.stuck = False  # a reader found the lock held too long: the ring is given up

    @classmethod
    def create(cls, slots: int, slot_bytes: int, context: Any = None) -> FrameRing:
        """A new ring (this process owns it: :meth:`close` frees it). OSError when the
        system has not that much shared memory."""
        slots, slot_bytes = max(1, int(slots)), max(1, int(slot_bytes))
        ctx = context or multiprocessing.get_context("spawn")
        shm = shared_memory.SharedMemory(create=True, size=slots * (_HDR * 8 + slot_bytes))
        ring = cls(shm, RingHandle(shm.name, slots, slot_bytes, ctx.Lock()), owner=True)
        ring._hdr[:, 0] = -1
        return ring

    @classmethod
    def attach(cls, handle: RingHandle) -> FrameRing:
        """The ring of ``handle``, made by another process (FileNotFoundError: it is gone)."""
        return cls(shared_memory.SharedMemory(name=handle.name), handle, owner=False)

    def put(self, index: int, image: NDArray) -> bool:
        """Copy frame ``index``'s image into its slot, as the session's file gives it back
        (:func:`sessions.images.check_image`: (H, W, 1) becomes (H, W)), so that a reader
        runs on what ``labrig process`` would; False (nothing stored) when it does not
        fit, is no lossless image, or a reader holds the ring right now (never waits)."""
        if self.closed:
            return False
        try:
            a = check_image(image)
        except ValueError:
            return False
        if a.nbytes > self.handle.slot_bytes:
            return False
        if not self.handle.lock.acquire(block=False):
            return False
        try:
            k = int(index) % self.handle.slots
            self._hdr[k, 0] = -1  # no reader takes a half-written slot (we hold the lock)
            flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
            self._data[k, :flat.size] = flat
            shape = a.shape + (0,) * (3 - a.ndim)
            self._hdr[k, 1:] = (_DTYPES.index(a.dtype), a.ndim, *shape)
            self._hdr[k, 0] = int(index)
        finally:
            self.handle.lock.release()
        return True

    #: the longest a reader waits for the lock (s): a copy takes milliseconds, so a lock
    #: held longer was left by a process killed while it held it: the ring is then given
    #: up, and the files read instead (a reader at the idle CPU priority, which other work
    #: can starve while it holds the lock, should not use the ring at all)
    LOCK_TIMEOUT_S = 1.0

    def get(self, index: int) -> NDArray | None:
        """A copy of frame ``index``'s image, or None when its slot holds another frame
        (or the ring is given up: see :attr:`LOCK_TIMEOUT_S`)."""
        if self.closed or self.stuck:
            return None
        if not self.handle.lock.acquire(timeout=self.LOCK_TIMEOUT_S):
            self.stuck = True
            return None
        try:
            k = int(index) % self.handle.slots
            if int(self._hdr[k, 0]) != int(index):
                return None
            code, ndim, rows, cols, chans = (int(x) for x in self._hdr[k, 1:])
            dtype = _DTYPES[code]
            shape = (rows, cols, chans)[:ndim]
            n = int(np.prod(shape)) * dtype.itemsize
            return self._data[k, :n].copy().view(dtype).reshape(shape)
        finally:
            self.handle.lock.release()

    def close(self) -> None:
        """Detach (and, in the process that made it, free the memory)."""
        if self.closed:
            return
        self.closed = True
        self._hdr = self._data = None  # type: ignore[assignment] # the views pin the buffer
        with contextlib.suppress(Exception):
            self._shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):
                self._shm.unlink()
