"""Where an imported step's command is steady: the planned window, found to the sample.

Owned here so the importer stays one concern: reading and splitting
recordings. See :func:`steady_part`.
"""

from __future__ import annotations

import math

import numpy as np

from ..excitation.protocol import HARMONICS

__all__ = ["steady_part"]


#: Least tolerance on the command's amplitude (and phase), relative to its steady amplitude.
_AMPLITUDE_TOLERANCE = 0.005
#: Robust standard deviations of the windows' amplitudes that a steady command's may stray.
_NOISE_SIGMAS = 5.0
#: Samples of a step whose window sums are formed at once.
_CHUNK = 1 << 18
#: Most windows a step's command is fitted in (their stride grows for longer steps).
_MAX_WINDOWS = 1 << 20
#: Most samples a period is followed by (longer periods are followed every few samples).
_MAX_PER_PERIOD = 1 << 16
#: Alarms of a CUSUM that the deviation after them does not confirm, before one is taken.
_MAX_FALSE_ALARMS = 8
#: Deviation after an alarm (relative to the amplitude) that makes the change abrupt.
_ABRUPT = 0.5


def _geometric(theta: float, n: int) -> complex:
    """Return ``sum(exp(1j * theta * k) for k in range(n))`` in closed form."""
    half = 0.5 * theta
    return complex(np.exp(1j * half * (n - 1)) * (math.sin(n * half) / math.sin(half)))


def _local_fits(x: np.ndarray, omega: float, length: int, stride: int):
    """Fit ``a cos + b sin + c`` at ``omega`` to every window of ``length`` samples.

    The windows start every ``stride`` samples (``length`` a multiple of it).
    Returns each window's amplitude ``hypot(a, b)`` and residual RMS. The sums
    over a window are differences of running sums of per-stride block sums,
    in the phase of the step's start; rotated to the window's start they meet
    one Gram matrix, the same for every window.
    """
    n_blocks = x.size // stride
    blocks = np.empty((n_blocks, 4))
    chunk = max(stride, _CHUNK // stride * stride)
    for start in range(0, n_blocks * stride, chunk):
        stop = min(start + chunk, n_blocks * stride)
        phase = omega * np.arange(start, stop)
        seg = x[start:stop]
        prod = np.stack([seg * np.cos(phase), seg * np.sin(phase), seg, seg * seg])
        blocks[start // stride : stop // stride] = prod.reshape(4, -1, stride).sum(axis=2).T
    sums = np.concatenate([np.zeros((1, 4)), np.cumsum(blocks, axis=0)])
    per = length // stride
    win = sums[per:] - sums[:-per]  # (windows, 4)
    theta = omega * stride * np.arange(win.shape[0])
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    q = np.stack(
        [cos_t * win[:, 0] + sin_t * win[:, 1], cos_t * win[:, 1] - sin_t * win[:, 0], win[:, 2]]
    )
    s1, s2 = _geometric(omega, length), _geometric(2 * omega, length)
    gram = np.array(
        [
            [(length + s2.real) / 2, s2.imag / 2, s1.real],
            [s2.imag / 2, (length - s2.real) / 2, s1.imag],
            [s1.real, s1.imag, length],
        ]
    )
    coef = np.linalg.solve(gram, q)
    rss = np.maximum(win[:, 3] - np.sum(q * coef, axis=0), 0.0)
    return np.hypot(coef[0], coef[1]), np.sqrt(rss / length)


def _steady_run(
    x: np.ndarray, omega: float, anchor: int, length: int, order: np.ndarray, kappa: float
) -> int | None:
    """Follow a steady command from its anchor window through the samples ``order``.

    The anchor is the fit of an offset, the fundamental and its harmonics to
    ``length`` samples from ``anchor``. Four CUSUMs of the residual from it,
    projected on its fundamental, look for an amplitude below or above the
    anchor's, or a phase ahead or behind it, by more than the relative
    tolerance ``kappa`` (widened by the anchor's own uncertainty). Where one
    alarms, the change is placed where its sum was least, that sum taken again
    with a reference half-way to the deviation in the quarter period after the
    alarm (at most the noise, or four times ``kappa``); an abrupt change (rest,
    another frequency: half the amplitude or more) is moved on past the samples
    that do not raise that sum by more than the noise (those near a zero
    crossing). So an abrupt change is placed to within a sample or so through
    noise, and a ramp about where its deficit reaches the reference.

    Returns how many of the samples in ``order`` are steady (all, when no
    CUSUM alarms), or None when the anchor has no amplitude.
    """
    harmonics = max(1, min(HARMONICS, (length // 2 - 1) // 2))

    def basis(k: np.ndarray) -> np.ndarray:
        phase = omega * (k - anchor)
        cols = [np.ones(k.size)]
        for h in range(1, harmonics + 1):
            cols += [np.cos(h * phase), np.sin(h * phase)]
        return np.column_stack(cols)

    k = np.arange(anchor, anchor + length, max(1, -(-length // _MAX_PER_PERIOD)))
    a = basis(k)
    coef = np.linalg.solve(a.T @ a, a.T @ x[k])
    amp = math.hypot(coef[1], coef[2])
    if not amp > 0:
        return None
    if order.size == 0:
        return 0
    spread = math.sqrt(float(np.sum((x[k] - a @ coef) ** 2)) / max(1, k.size - coef.size)) / amp
    a = basis(order)
    residual = (x[order] - a @ coef) / (amp * amp)
    deviation = (residual * amp) ** 2  # relative to the amplitude, squared
    inphase = a[:, 1:3] @ coef[1:3]
    quadrature = a[:, 1:3] @ np.array([coef[2], -coef[1]])
    kappa = kappa + 2.0 * spread * math.sqrt(2.0 / k.size)
    widest = max(kappa, min(4.0 * kappa, spread))
    # a false alarm in about one scan in a thousand (Wald's approximation); at least kappa
    level = max(kappa, spread * spread * math.log(4000.0 * order.size) / (2.0 * kappa))
    quarter = max(1, order.size * length // (4 * max(1, abs(int(order[-1]) - int(order[0])))))
    steady = order.size
    for proj in (inphase, quadrature):
        u, w = residual * proj, proj * proj / (amp * amp)
        for sign in (-1.0, 1.0):
            end = _alarm(sign * u - kappa * w, level, 0)
            for _ in range(_MAX_FALSE_ALARMS):
                if end is None:
                    break
                after = slice(end, end + quarter) if end < order.size else slice(end - 1, end)
                seen = float(np.sum(sign * u[after])) / max(float(np.sum(w[after])), 1e-300)
                if seen > kappa:
                    break  # the deviation stands after the alarm
                end = _alarm(sign * u - kappa * w, level, end)  # noise: on from there
            if end is None:
                continue
            ref = min(max(0.5 * seen, kappa), widest)
            walk = np.concatenate(([0.0], np.cumsum(sign * u[:end] - ref * w[:end])))
            least = int(np.argmin(walk))
            if np.mean(deviation[after]) >= 0.5 * _ABRUPT**2:  # (a sine's mean square: 1/2)
                # on past the least sum while the rise since is within the noise (3 sigma),
                # and each sample too: those near a zero crossing tell little of the change
                far = deviation[least:end] > (widest + 4.0 * spread) ** 2
                stop = int(np.argmax(far)) if far.any() else end - least
                weight = np.cumsum(w[least : least + stop])
                rise = walk[least + 1 : least + 1 + stop] - walk[least]
                within = np.flatnonzero(rise <= 3.0 * spread * np.sqrt(weight))
                least += int(within[-1]) + 1 if within.size else 0
            steady = min(steady, least)
    return steady


def _alarm(increments: np.ndarray, level: float, start: int) -> int | None:
    """Return one past the first sample from ``start`` where a CUSUM exceeds ``level``.

    The CUSUM (Page's) of ``increments`` starts at ``start``; None if it never does.
    """
    walk = np.cumsum(increments[start:])
    alarm = np.flatnonzero(walk - np.minimum.accumulate(np.minimum(walk, 0.0)) > level)
    return start + int(alarm[0]) + 1 if alarm.size else None


def steady_part(command: np.ndarray, t: np.ndarray, f: float) -> tuple[int, int]:
    """Find the stretch of a step where the command is steady, to the sample.

    A sine at ``f`` and an offset are fitted to each window of about one
    period, every sixteenth of a period. The windows whose amplitude is within
    a tolerance of the steady amplitude (the median of those near the
    largest that the sine fits about best), and whose residual is not large,
    are steady; the tolerance is 0.5 %, or 5 robust standard deviations of
    the windows' amplitudes if larger. From a window half a period inside the
    first (and the last) steady one, the steady part is then followed outward
    sample by sample (:func:`_steady_run`) for as long as the command stays
    within that tolerance of the sine and harmonics fitted there, in amplitude
    and in phase. A ramp (or rest, or another frequency) is left out; an abrupt
    start or end keeps every sample, and so does a partial period at the end.
    Returns the whole step when it is too short to tell (about a period).
    """
    n = command.size
    if n < 2:
        return 0, n
    period = 1.0 / (f * (t[1] - t[0]))  # samples
    if not (math.isfinite(period) and period >= 4):  # (a step that fast is refused anyway)
        return 0, n
    # windows every 1/16 period; at most about 2**20 of them (a stride of at most a period)
    stride = min(max(1, int(period // 16), -(-n // _MAX_WINDOWS)), max(1, int(period)))
    length = stride * math.ceil(period / stride - 1e-9)
    if not (3 <= length and n >= length + stride):
        return 0, n
    omega = 2 * math.pi / period
    x = command - np.median(command)
    peak = float(np.abs(x).max())
    if not peak > 0:
        return 0, n
    x = x / peak  # of order one, however small or large the command
    amp, rms = _local_fits(x, omega, length, stride)
    if not amp.max() > 0:
        return 0, n
    # the steady amplitude: of the larger windows, those a sine at f fits about best
    top = amp >= 0.5 * amp.max()
    misfit = rms[top] / amp[top]
    top[top] = misfit <= 3 * misfit.min() + 0.02
    ref = float(np.median(amp[top]))
    near = top & (np.abs(amp - ref) <= 0.1 * ref)
    if not near.any():  # (no one amplitude: two medians apart)
        return 0, n
    ref = float(np.median(amp[near]))
    scatter = 1.4826 * float(np.median(np.abs(amp[near] - ref)))
    tol = min(max(_AMPLITUDE_TOLERANCE * ref, _NOISE_SIGMAS * scatter), 0.2 * ref)
    noise = float(np.median(rms[near]))
    steady = (np.abs(amp - ref) <= tol) & (rms <= 2 * noise + 2 * _AMPLITUDE_TOLERANCE * ref)
    if not steady.any():
        return 0, n
    first, last = (int(i) * stride for i in np.flatnonzero(steady)[[0, -1]])
    kappa = tol / ref
    half = length // 2
    inset = min(stride * round(half / stride), last - first)  # clear of a ramp's last samples
    every = max(1, -(-length // _MAX_PER_PERIOD))
    # ramp-in side: back from the middle of the window half a period in
    anchor = first + inset
    stop = max(0, first - length - stride)
    back = np.arange(anchor + half - 1, stop - 1, -every)
    kept = _steady_run(x, omega, anchor, length, back, kappa)
    if kept is None:
        lo = first
    else:
        lo = stop if kept == back.size else int(back[kept - 1]) if kept else anchor + half
    # ramp-out side: on from the middle of the window half a period back
    anchor = last - inset
    stop = min(n, last + 2 * length + stride)
    on = np.arange(anchor + half, stop, every)
    kept = _steady_run(x, omega, anchor, length, on, kappa)
    if kept is None:
        hi = last + length
    else:
        hi = stop if kept == on.size else int(on[kept - 1]) + 1 if kept else anchor + half
    if hi <= lo:
        return first, last + length
    return lo, hi
