"""The fit's weights: each step's joint covariance, whitened one block per step.

A step gives one point of each measured output (tension and position); their
errors correlate (both divide by the same measured command phasor). The fit's
residual is the raw complex misfit, in parts ``[Re, Im]`` of every point,
multiplied by a block-diagonal whitening matrix: for every step of every
dataset, the (Re, Im) parts of all its points that the fit uses form one
block, whose covariance ``C = L L^T`` (from the points' ``covariance`` and
``cross_covariance``) is whitened by ``L^-1``. The sum of squares is then the
generalised least-squares chi-square. Without cross terms (one output, or
schema-1 files) a block is one point's 2 x 2, and with uncorrelated parts of
equal variance the weight is ``sqrt(2) / sigma``, as before.

Points pair by dataset (name and alpha), step index and frequency; a step
index below 0 (an FRF file without steps) pairs nothing, and neither does a
dataset name that holds an output twice (two archives of one file stem:
which points belong together is not known). Cross terms that the points'
own variances do not allow (a correlation matrix not positive
semi-definite, as a forged file may hold) are not used. ``L`` is lower-triangular and blocks are
ordered as the datasets are, so the first dataset's rows of a block carry its
own marginal chi-square and the later ones what is left given it: chi-square
split by dataset still sums to the total.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..frf import FrequencyResponse

__all__ = ["Whitening", "whitening"]

#: Eigenvalues of a block's correlation matrix below this are raised to it: an
#: estimated coherence of 1 would give a weight without bound.
_MIN_EIGEN = 1e-6


@dataclass(frozen=True)
class Whitening:
    """Blocks of the whitening matrix, grouped by size.

    Attributes
    ----------
    blocks : tuple of (ndarray, ndarray)
        Per block size b: indices into the residual (k, b) and the whitening
        matrices (k, b, b).
    n_cross : int
        Blocks that join more than one point (steps whose correlation is used).
    """

    blocks: tuple[tuple[NDArray[np.int64], NDArray[np.float64]], ...]
    n_cross: int

    def apply(self, e: NDArray[np.float64]) -> NDArray[np.float64]:
        """Whiten a raw residual vector (parts of every point, in the fit's order)."""
        out = np.empty_like(e)
        for index, matrix in self.blocks:
            out[index] = np.einsum("kij,kj->ki", matrix, e[index])
        return out


def whitening(frfs: Sequence[FrequencyResponse]) -> Whitening:
    """Build the whitening of the residual ``[Re_0, Im_0, Re_1, Im_1, ...]`` of ``frfs``.

    Dataset ``i`` with ``n_i`` points occupies ``2 n_i`` entries from its
    offset: its real parts, then its imaginary parts (as the fit orders them).
    """
    offsets = np.cumsum([0] + [2 * len(f) for f in frfs])
    by_size: dict[int, tuple[list[list[int]], list[NDArray[np.float64]]]] = {}
    n_cross = 0
    for members in _blocks(frfs):
        index, cov = [], np.zeros((2 * len(members), 2 * len(members)))
        for a, (i, k) in enumerate(members):
            n = len(frfs[i])
            index.extend([offsets[i] + k, offsets[i] + n + k])
            cov[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = frfs[i].covariance[k]
            for b, (j, q) in enumerate(members[:a]):
                block = _cross(frfs[j], q, frfs[i], k)
                cov[2 * b : 2 * b + 2, 2 * a : 2 * a + 2] = block
                cov[2 * a : 2 * a + 2, 2 * b : 2 * b + 2] = block.T
        inverse = _inverse_cholesky(cov)
        if inverse is None:  # cross terms beyond what the variances allow: not used
            for a in range(len(members)):
                own = cov[2 * a : 2 * a + 2, 2 * a : 2 * a + 2].copy()
                cov[2 * a : 2 * a + 2, :] = 0.0
                cov[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = own
            inverse = _inverse_cholesky(cov)
            if inverse is None:  # not even the points' own: each part by its variance
                inverse = np.diag(1.0 / np.sqrt(np.maximum(np.diag(cov), 1e-300)))
        else:
            n_cross += len(members) > 1
        lists = by_size.setdefault(len(index), ([], []))
        lists[0].append(index)
        lists[1].append(inverse)
    blocks = tuple(
        (np.asarray(index, dtype=np.int64), np.stack(matrices))
        for index, matrices in by_size.values()
    )
    return Whitening(blocks, int(n_cross))


def _cross(first: FrequencyResponse, q: int, second: FrequencyResponse, k: int):
    """Cov(parts of ``first[q]``, parts of ``second[k]``): from either record; unknown is 0."""
    cross = first.cross_covariance.get(second.output)
    if cross is not None and np.isfinite(cross[q]).all():
        return cross[q]
    cross = second.cross_covariance.get(first.output)
    if cross is not None and np.isfinite(cross[k]).all():
        return cross[k].T
    return np.zeros((2, 2))  # not known: taken as uncorrelated


def _blocks(frfs: Sequence[FrequencyResponse]) -> list[list[tuple[int, int]]]:
    """Group points ``(dataset index, point index)`` into blocks, one per step and dataset.

    A block joins points of distinct outputs of one dataset (name and alpha)
    at one step and frequency. A point without a step (index below 0) is a
    block of its own, and so is every point of a dataset name that holds an
    output twice (two archives of one file stem, say): which of them pair is
    not known, so none do.
    """
    counts: dict[tuple[str, str], int] = {}
    for f in frfs:
        counts[(f.dataset, f.output)] = counts.get((f.dataset, f.output), 0) + 1
    repeated = {name for (name, _), count in counts.items() if count > 1}
    steps: dict[tuple[str, float, int, float], list[tuple[int, int]]] = {}
    out: list[list[tuple[int, int]]] = []
    for i, f in enumerate(frfs):
        for k, step in enumerate(f.step.tolist()):
            if step < 0 or f.dataset in repeated:
                out.append([(i, k)])
            else:
                key = (f.dataset, f.alpha, step, float(f.frequency_hz[k]))
                steps.setdefault(key, []).append((i, k))
    for members in steps.values():
        seen: set[str] = set()
        joint = []
        for i, k in members:
            if frfs[i].output in seen:
                out.append([(i, k)])
            else:
                seen.add(frfs[i].output)
                joint.append((i, k))
        out.append(joint)
    return out


def _inverse_cholesky(cov: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """``L^-1`` of ``cov = L L^T``.

    Each part's variance is held to at least ``_MIN_EIGEN`` times its
    point's largest (a part of zero variance would weigh without bound), and
    the correlation's eigenvalues are raised to ``_MIN_EIGEN`` (an estimated
    coherence of 1). Returns None when the correlation is not positive
    semi-definite beyond rounding (cross terms the variances do not allow),
    and NaN weights for a point of no finite variance, which the fit cannot
    use.
    """
    var = np.diag(cov).copy()
    if not (np.isfinite(cov).all() and np.all(var.reshape(-1, 2).max(axis=1) > 0)):
        return np.full(cov.shape, np.nan)
    floor = _MIN_EIGEN * np.repeat(var.reshape(-1, 2).max(axis=1), 2)
    d = np.sqrt(np.maximum(var, floor))
    corr = cov / np.outer(d, d)
    np.fill_diagonal(corr, 1.0)
    values, vectors = np.linalg.eigh((corr + corr.T) / 2)
    if values.min() < -_MIN_EIGEN:
        return None
    if values.min() < _MIN_EIGEN:
        corr = (vectors * np.maximum(values, _MIN_EIGEN)) @ vectors.T
        corr = corr / np.sqrt(np.outer(np.diag(corr), np.diag(corr)))
    try:
        lower = np.linalg.cholesky(corr) * d[:, None]
    except np.linalg.LinAlgError:
        return None
    return np.linalg.inv(lower)
