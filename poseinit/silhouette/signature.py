"""A polar signature of a silhouette, and the search of the in-plane roll by correlation.

The database views are rendered at one roll (the model's +z axis up in the image); the
measured silhouette can be at any roll. The polar signature is a histogram of the contour
around the region's centroid: ``n_angular`` bins of the angle (from +u towards +v) by a
few bins of the distance divided by ``sqrt(area)`` (scale invariant), each contour pixel
weighted by its arc length, softly binned (linear interpolation between neighbouring bins)
and smoothed along the angle, then square-rooted (so that the L2 distance between two
signatures is the Hellinger distance of their histograms). A roll of the image by ``psi``
shifts the signature's angular axis circularly by ``psi / bin``, so the distance to a view
at every roll is one circular cross-correlation, computed for all views at once with the
FFT; the best shift of each view gives its roll hypothesis (refined to a fraction of a bin
by a parabola through the peak).

This is the coarse stage that finds candidate (view, roll) pairs cheaply; the shape-context
matching (:mod:`poseinit.silhouette.shape_context`) then decides among the best of them.

References
----------
Belongie et al. 2002, Sec. 3.1 (log-polar histograms of contour points); the centroid
polar histogram is the "global" version used here for the roll, in the spirit of the
rotation search by circular correlation of angular signatures (e.g. Zhang and Lu, "A
Comparative Study of Fourier Descriptors for Shape Representation and Retrieval", 2002).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rigcore.config import check_limits, limits

__all__ = ["SignatureParams", "polar_signature", "roll_correlation", "best_rolls"]


@dataclass(frozen=True)
class SignatureParams:
    """Binning of the polar signature.

    Attributes
    ----------
    radial_edges : inner edges of the distance bins, in units of ``sqrt(area)`` (the last
        bin is open-ended). A box seen side-on has its outline between about 0.3 and 0.8.
    n_angular : angular bins over 2 pi.
    smooth_bins : Gaussian smoothing along the angle (sigma, in bins).
    """

    radial_edges: tuple[float, ...] = (0.0, 0.35, 0.5, 0.65, 0.8, 1.0, 1.3)
    n_angular: int = field(default=72, metadata=limits(ge=4))
    smooth_bins: float = 1.0

    def __post_init__(self) -> None:
        e = np.asarray(self.radial_edges, dtype=float)
        if len(e) < 1 or e[0] != 0.0 or np.any(np.diff(e) <= 0):
            raise ValueError("radial_edges must start at 0 and increase")
        check_limits(self)

    @property
    def n_radial(self) -> int:
        return len(self.radial_edges)

    @property
    def bin_rad(self) -> float:
        return 2 * np.pi / int(self.n_angular)


def polar_signature(contour: ArrayLike, centroid: ArrayLike, area: float,
                    params: SignatureParams | None = None) -> NDArray[np.float32]:
    """The polar signature (n_radial, n_angular) float32 of a dense closed contour.

    Parameters
    ----------
    contour : (K, 2) dense contour pixels ``(u, v)``.
    centroid : (2,) the region's centroid, pixels.
    area : the region's area, pixels^2.
    params : :class:`SignatureParams`.

    Returns
    -------
    Square roots of a histogram summing to 1 (unit L2 norm).
    """
    p = params or SignatureParams()
    P = np.asarray(contour, dtype=float)
    if len(P) < 3 or not area > 0:
        raise ValueError("a polar signature needs a contour of >= 3 points around some area")
    d = P - np.asarray(centroid, dtype=float)
    r = np.hypot(d[:, 0], d[:, 1]) / np.sqrt(float(area))
    th = np.arctan2(d[:, 1], d[:, 0]) % (2 * np.pi)
    seg = np.linalg.norm(np.diff(np.vstack([P[-1:], P, P[:1]]), axis=0), axis=1)
    w = 0.5 * (seg[:-1] + seg[1:])
    A = int(p.n_angular)
    R = p.n_radial
    # soft angular binning between the two nearest bin centres
    x = th / p.bin_rad - 0.5
    a0 = np.floor(x).astype(np.int64)
    fa = x - a0
    # soft radial binning between bin centres (the open last bin keeps what lies beyond)
    e = np.asarray(p.radial_edges, dtype=float)
    centres = np.append(0.5 * (e[:-1] + e[1:]), e[-1] + 0.5 * (e[-1] - e[-2]) if R > 1 else 1.0)
    rr = np.clip(r, centres[0], centres[-1])
    r0 = np.clip(np.searchsorted(centres, rr, side="right") - 1, 0, max(R - 2, 0))
    if R > 1:
        fr = np.clip((rr - centres[r0]) / (centres[r0 + 1] - centres[r0]), 0.0, 1.0)
    else:
        fr = np.zeros_like(rr)
    H = np.zeros((R, A))
    for dr, wr in ((0, 1.0 - fr), (1, fr)):
        ri = np.minimum(r0 + dr, R - 1)
        for da, wa in ((0, 1.0 - fa), (1, fa)):
            np.add.at(H, (ri, (a0 + da) % A), w * wr * wa)
    if p.smooth_bins > 0:
        k = np.arange(A)
        k = np.minimum(k, A - k)
        g = np.exp(-0.5 * (k / p.smooth_bins) ** 2)
        H = np.real(np.fft.ifft(np.fft.fft(H, axis=1) * np.fft.fft(g / g.sum())[None, :], axis=1))
    H = np.maximum(H, 0.0)
    H /= max(H.sum(), 1e-300)
    return np.sqrt(H).astype(np.float32)


def roll_correlation(measured: ArrayLike, views: ArrayLike | None = None,
                     spectra: ArrayLike | None = None) -> NDArray[np.float64]:
    """Correlation (V, n_angular) of a measured signature with views at every roll shift.

    ``C[v, s] = sum_{r, a} M[r, a + s] * S_v[r, a]``: the measured silhouette matches view
    ``v`` rotated by ``s`` angular bins. Signatures have unit L2 norm, so the Hellinger
    distance at shift ``s`` is ``sqrt(2 - 2 C)``. ``spectra`` may replace ``views`` by
    their precomputed conjugate spectra (:meth:`ViewDatabase.signature_spectra`).
    """
    M = np.asarray(measured, dtype=np.float64)
    if spectra is not None:
        FSc = np.asarray(spectra)
        if FSc.ndim == 2:
            FSc = FSc[None]
        if FSc.shape[1:] != (M.shape[0], M.shape[-1] // 2 + 1):
            raise ValueError(f"spectra shape {FSc.shape[1:]} does not fit signature {M.shape}")
    else:
        S = np.asarray(views, dtype=np.float64)
        if S.ndim == 2:
            S = S[None]
        if M.shape != S.shape[1:]:
            raise ValueError(f"signature shapes differ: {M.shape} vs views {S.shape[1:]}")
        FSc = np.conj(np.fft.rfft(S, axis=-1))
    FM = np.fft.rfft(M, axis=-1)
    return np.fft.irfft(np.einsum("ra,vra->va", FM, FSc), n=M.shape[-1], axis=-1)


def best_rolls(corr: ArrayLike, bin_rad: float, peaks: int = 2,
               min_separation_bins: int = 6) -> tuple[NDArray, NDArray]:
    """The best roll hypotheses of every view from :func:`roll_correlation`.

    Returns ``(roll_rad, score)``, each (V, peaks): the ``peaks`` highest local maxima of
    each view's correlation at least ``min_separation_bins`` apart (a silhouette with a
    near-symmetry has two good rolls), refined by a parabola through the peak, and their
    correlation (higher is better; NaN when a view has fewer peaks).
    """
    C = np.array(corr, dtype=np.float64)
    V, A = C.shape
    rolls = np.full((V, peaks), np.nan)
    scores = np.full((V, peaks), np.nan)
    work = C.copy()
    ar = np.arange(V)
    for k in range(peaks):
        s = np.argmax(work, axis=1)
        c0 = C[ar, s]
        valid = np.isfinite(work[ar, s])
        cm, cp = C[ar, (s - 1) % A], C[ar, (s + 1) % A]
        den = cm - 2 * c0 + cp
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(den < 0, 0.5 * (cm - cp) / den, 0.0)
        off = np.clip(off, -0.5, 0.5)
        rolls[valid, k] = ((s + off) * bin_rad)[valid] % (2 * np.pi)
        scores[valid, k] = (c0 - 0.25 * (cm - cp) * off)[valid]
        # suppress the neighbourhood of this peak
        for d in range(-min_separation_bins + 1, min_separation_bins):
            work[ar, (s + d) % A] = -np.inf
    return rolls, scores
