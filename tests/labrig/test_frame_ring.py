"""The live frames' shared-memory ring (:mod:`labrig.frame_ring`): the pixels a reader gets
are exactly those put, a slot reused by a later frame is no longer the earlier frame's, a
put never waits, and the memory is freed by the process that made it."""

from __future__ import annotations

import multiprocessing

import numpy as np
import pytest

from labrig.frame_ring import FrameRing

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def ring():
    r = FrameRing.create(3, 64 * 48 * 3)
    yield r
    r.close()


def _image(seed: int, shape=(48, 64, 3), dtype=np.uint8):
    rng = np.random.default_rng(seed)
    return rng.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype, endpoint=True)


def test_a_frame_comes_back_exactly_as_put(ring):
    colour = _image(1)
    grey16 = _image(2, (48, 64), np.uint16)
    assert ring.put(7, colour) and ring.put(8, grey16)
    a, b = ring.get(7), ring.get(8)
    assert a.dtype == np.uint8 and a.shape == colour.shape
    np.testing.assert_array_equal(a, colour)
    assert b.dtype == np.uint16 and b.shape == grey16.shape
    np.testing.assert_array_equal(b, grey16)
    # a copy: the slot can be reused while the reader works on it
    a[:] = 0
    np.testing.assert_array_equal(ring.get(7), colour)


def test_a_one_channel_image_comes_back_as_the_session_file_gives_it(ring):
    # a PNG of an (H, W, 1) frame reads back as (H, W): the ring's reader sees the same
    grey = _image(3, (48, 64, 1))
    assert ring.put(3, grey)
    got = ring.get(3)
    assert got.shape == (48, 64)
    np.testing.assert_array_equal(got, grey[:, :, 0])


def test_a_slot_taken_by_a_later_frame_no_longer_answers_for_the_earlier(ring):
    assert ring.put(1, _image(1))
    assert ring.get(2) is None  # never put (its slot is empty)
    assert ring.put(4, _image(4))  # 4 % 3 == 1 % 3: the same slot
    assert ring.get(1) is None
    np.testing.assert_array_equal(ring.get(4), _image(4))


def test_what_does_not_fit_is_not_stored(ring):
    assert not ring.put(0, _image(0, (49, 64, 3)))  # one row too many
    assert not ring.put(0, np.zeros((48, 64), np.float32))  # not a lossless image type
    assert not ring.put(0, np.zeros(10, np.uint8))  # not an image
    assert ring.get(0) is None


def test_a_put_does_not_wait_for_a_reader(ring):
    ring.handle.lock.acquire()  # a reader copying out
    try:
        assert not ring.put(0, _image(0))
    finally:
        ring.handle.lock.release()
    assert ring.get(0) is None
    assert ring.put(0, _image(0))


def _read_in_child(handle, index, q) -> None:
    r = FrameRing.attach(handle)
    try:
        img = r.get(index)
        q.put(None if img is None else img.tobytes())
    finally:
        r.close()


def test_another_process_reads_the_pixels_and_the_owner_frees_them():
    ctx = multiprocessing.get_context("spawn")
    ring = FrameRing.create(2, 64 * 48 * 3, ctx)
    try:
        img = _image(5)
        assert ring.put(5, img)
        q = ctx.Queue()
        p = ctx.Process(target=_read_in_child, args=(ring.handle, 5, q))
        p.start()
        got = q.get(timeout=60)
        p.join(timeout=60)
        assert p.exitcode == 0 and got == img.tobytes()
        assert ring.get(5) is not None  # the child's close did not free the owner's ring
    finally:
        handle = ring.handle
        ring.close()
    assert ring.get(5) is None and not ring.put(6, img)
    with pytest.raises(FileNotFoundError):
        FrameRing.attach(handle)


def _hold_the_lock_and_die(handle) -> None:
    import os

    handle.lock.acquire()
    os._exit(0)  # killed while holding it: the lock is never released


def test_a_lock_left_by_a_killed_process_gives_the_ring_up_not_a_hang():
    ctx = multiprocessing.get_context("spawn")
    ring = FrameRing.create(2, 64 * 48 * 3, ctx)
    try:
        assert ring.put(1, _image(1))
        p = ctx.Process(target=_hold_the_lock_and_die, args=(ring.handle,))
        p.start()
        p.join(timeout=60)
        assert p.exitcode == 0
        assert ring.get(1) is None and ring.stuck  # waited LOCK_TIMEOUT_S, then gave up
        assert ring.get(1) is None  # and does not wait again
        assert not ring.put(2, _image(2))  # the writer never waits
    finally:
        ring.close()
