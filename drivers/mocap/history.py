"""A bounded time series of one rigid body's poses, queried by interpolation.

Samples are stored on the server's clock (mid-exposure, seconds) so that a
later, better clock estimate applies to all of them. A query between two
tracked samples is interpolated (SLERP for the rotation, linear for the
position, :func:`rigcore.geometry.interpolate_poses`); it is invalid when the
two samples are further apart than ``max_gap_s``, or when a sample flagged
"tracking lost" lies between them. Outside the tracked samples the nearest one
is held up to ``max_extrapolation_s`` (no motion is extrapolated); beyond, invalid.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from rigcore import geometry as g

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BodyPose:
    """The answer to "pose of body B at time t".

    ``T_world_body`` is the 4x4 pose (identity when invalid); ``reason`` says why
    a pose is invalid ("ok" when valid).
    """

    valid: bool
    T_world_body: Array
    reason: str
    host_time_s: float
    extrapolated_s: float = 0.0  # > 0: the pose of the nearest tracked sample, held


class PoseHistory:
    """Poses of one body on the server clock, the oldest dropped after ``keep_s`` seconds."""

    def __init__(self, keep_s: float = 600.0, initial_capacity: int = 4096) -> None:
        self.keep_s = float(keep_s)
        cap = max(16, int(initial_capacity))
        self._t = np.empty(cap)
        self._p = np.empty((cap, 3))
        self._q = np.empty((cap, 4))
        self._ok = np.empty(cap, dtype=bool)
        self._start = 0
        self._n = 0  # one past the last sample
        self._sorted = True
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self._n - self._start

    def append(self, t_s: float, pos: tuple | Array, quat_xyzw: tuple | Array,
               tracked: bool) -> None:
        """Add one sample (server seconds, metres, quaternion x, y, z, w)."""
        with self._lock:
            if self._n == len(self._t):
                self._grow()
            i = self._n
            if i > self._start and t_s <= self._t[i - 1]:
                self._sorted = False
            self._t[i] = t_s
            self._p[i] = pos
            self._q[i] = quat_xyzw
            self._ok[i] = tracked
            self._n = i + 1
            if self._t[self._start] < t_s - self.keep_s:
                self._start = int(np.searchsorted(self._t[self._start:self._n],
                                                  t_s - self.keep_s)) + self._start

    def _grow(self) -> None:
        live = slice(self._start, self._n)
        m = self._n - self._start
        cap = max(16, 2 * m) if m > len(self._t) // 2 else len(self._t)
        for name in ("_t", "_p", "_q", "_ok"):
            old = getattr(self, name)
            new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
            new[:m] = old[live]
            setattr(self, name, new)
        self._start, self._n = 0, m

    def _sort(self) -> None:
        s = slice(self._start, self._n)
        order = np.argsort(self._t[s], kind="stable")
        t = self._t[s][order]
        keep = np.ones(len(t), dtype=bool)
        keep[1:] = np.diff(t) > 0
        idx = order[keep]
        m = len(idx)
        for name in ("_t", "_p", "_q", "_ok"):
            arr = getattr(self, name)
            arr[self._start:self._start + m] = arr[s][idx]
        self._n = self._start + m
        self._sorted = True

    def snapshot(self) -> tuple[Array, Array, Array, NDArray[np.bool_]]:
        """Copies of (times, positions, quaternions, tracked) in time order."""
        with self._lock:
            if not self._sorted:
                self._sort()
            s = slice(self._start, self._n)
            return self._t[s].copy(), self._p[s].copy(), self._q[s].copy(), self._ok[s].copy()

    def query(self, t_query_s, max_gap_s: float, max_extrapolation_s: float = 0.0
              ) -> tuple[Array, NDArray[np.bool_], list[str], Array]:
        """Poses at server times ``t_query_s`` (M,).

        A query up to ``max_extrapolation_s`` before the first or after the last
        tracked sample holds that sample's pose (unless tracking was lost in between).

        Returns
        -------
        T : (M, 4, 4) poses (identity where invalid).
        valid : (M,) bool.
        reasons : M strings, "ok" where valid.
        extrapolated_s : (M,) how far outside the tracked samples each query lies (0 inside).
        """
        q = np.atleast_1d(np.asarray(t_query_s, dtype=float))
        T, valid, reasons, ext = self._query(q, float(max_gap_s), float(max_extrapolation_s))
        for i in np.flatnonzero(~np.isfinite(q)):
            reasons[i] = "time is not finite"
        return T, valid, reasons, ext

    def _query(self, q: Array, max_gap_s: float, max_ext_s: float):
        margin = max(max_gap_s, max_ext_s)
        with self._lock:
            if not self._sorted:
                self._sort()
            s = slice(self._start, self._n)
            t_all = self._t[s]
            if len(t_all) == 0 or not np.any(np.isfinite(q)):
                lo, hi = 0, 0
            else:
                # only the samples around the queries are needed
                lo = max(0, int(np.searchsorted(t_all, np.nanmin(q) - margin)) - 1)
                hi = min(len(t_all), int(np.searchsorted(t_all, np.nanmax(q) + margin)) + 1)
            t = t_all[lo:hi].copy()
            p = self._p[s][lo:hi].copy()
            qu = self._q[s][lo:hi].copy()
            ok = self._ok[s][lo:hi].copy()
        out = np.tile(np.eye(4), (len(q), 1, 1))
        ext = np.zeros(len(q))
        tt = t[ok]
        if len(tt) == 0:
            why = "tracking lost" if len(t) else "no samples"
            return out, np.zeros(len(q), dtype=bool), [why] * len(q), ext
        T = np.tile(np.eye(4), (len(tt), 1, 1))
        T[:, :3, :3] = Rotation.from_quat(qu[ok]).as_matrix()
        T[:, :3, 3] = p[ok]
        Tq, v = g.interpolate_poses(tt, T, q, max_extrapolation_s=max_ext_s, max_gap_s=max_gap_s)
        before, after = q < tt[0], q > tt[-1]
        ext = np.where(before, tt[0] - q, np.where(after, q - tt[-1], 0.0))
        # a sample with tracking lost between the query's tracked neighbours (or between
        # the query and the end sample it holds) voids it
        tu = t[~ok]
        j = np.clip(np.searchsorted(tt, q, side="right") - 1, 0, len(tt) - 1)
        j1 = np.clip(j + 1, 0, len(tt) - 1)
        a = np.where(before, q, tt[j])
        b = np.where(before, tt[0], np.where(after, q, tt[j1]))
        lost = (np.searchsorted(tu, b, side="right") - np.searchsorted(tu, a, side="left")) > 0
        lost &= ~(tt[j] == q)
        v &= ~lost
        out[v] = Tq[v]
        reasons = []
        for i in range(len(q)):
            if v[i]:
                reasons.append("ok")
            elif lost[i]:
                reasons.append("tracking lost")
            elif before[i]:
                reasons.append(f"{ext[i]:.3f} s before the first tracked sample")
            elif after[i]:
                reasons.append(f"{ext[i]:.3f} s after the last tracked sample")
            else:
                reasons.append(f"gap of {tt[j1[i]] - tt[j[i]]:.3f} s > max_gap_s {max_gap_s:g} s")
        return out, v, reasons, ext
