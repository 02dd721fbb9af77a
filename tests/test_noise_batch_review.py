"""Review of the noise model's batch (noise.local_noise_many) and the estimator's generator driver.

The claim under review: every window judged in a batch is judged exactly as
alone (to rounding), whatever else is in the batch; and a sweep estimated
through the driver (estimator._drive, BATCH_STEPS at a time) equals the old
estimator, step by step. The old noise model and estimator (before the
change, commit 747e464) are loaded from git where it is at hand.
"""

from __future__ import annotations

import importlib.util
import math
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.fft

from sysid_jms.frf import (
    EstimatorSettings,
    clear_plans,
    estimate_step,
    estimate_steps,
    noise,
    shape,
)
from sysid_jms.frf import estimator as new_estimator
from sysid_jms.frf.noise import NoiseRequest, local_noise, local_noise_many

ROOT = Path(__file__).resolve().parents[1]
OLD = "747e464"


def _old_module(name: str, path: str, replace: tuple[str, str] | None = None):
    """The module at ``path`` before the change, imported as ``sysid_jms.frf.<name>``.

    Its source comes from git (skipped where the history is not at hand) and
    is imported from a file, as any module is.
    """
    full = f"sysid_jms.frf.{name}"
    if full in sys.modules:
        return sys.modules[full]
    try:
        src = subprocess.run(
            ["git", "show", f"{OLD}:{path}"], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f"the old code ({OLD}) is not at hand")
    if replace is not None:
        src = src.replace(*replace)
    folder = Path(tempfile.mkdtemp(prefix="old_frf_"))
    (folder / f"{name}.py").write_text(src)
    spec = importlib.util.spec_from_file_location(full, folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    module.__package__ = "sysid_jms.frf"
    sys.modules[full] = module
    spec.loader.exec_module(module)
    return module


def old_noise():
    return _old_module("_review_old_noise", "sysid_jms/frf/noise.py")


def old_estimator():
    old_noise()
    return _old_module(
        "_review_old_estimator",
        "sysid_jms/frf/estimator.py",
        ("from .noise import", "from ._review_old_noise import"),
    )


def flat_kept(m):
    return np.ones(m // 2 + 1)


def assert_same(got, want, rtol=1e-10, what=""):
    """Two judgements of one window (lists of LocalNoise) agree to ``rtol``."""
    assert len(got) == len(want), what
    for a, b in zip(got, want, strict=True):
        scale = max(float(np.max(np.abs(b.spectrum))), 1e-300)
        assert np.max(np.abs(a.spectrum - b.spectrum), initial=0.0) <= rtol * scale, (
            what,
            a.spectrum,
            b.spectrum,
        )
        if math.isfinite(b.dof):
            assert a.dof == pytest.approx(b.dof, rel=rtol), what
        else:
            assert a.dof == b.dof, what
        assert a.colour.shape == b.colour.shape, what
        np.testing.assert_allclose(a.colour, b.colour, rtol=rtol, err_msg=what)
        np.testing.assert_allclose(a.colour_hz, b.colour_hz, rtol=rtol, err_msg=what)
        np.testing.assert_allclose(a.memory, b.memory, rtol=rtol, atol=1e-12, err_msg=what)
        # a batch pads the AR filters to its highest order with zeros
        taps = b.ar.shape[1] if b.ar.ndim == 2 else 0
        np.testing.assert_allclose(a.ar[:, :taps], b.ar, rtol=rtol, atol=1e-12, err_msg=what)
        assert not np.any(a.ar[:, taps:]), what


def lines_residual(seed: int, n: int = 150, count: int = 7, floor: float = 1e-8):
    """A residual of a few bin-centred lines over a white floor far below them.

    What a noise-free recording leaves in the residual where the regression
    does not fit a component (a harmonic above the fitted ones, hum locked to
    the window): its spectrum is a few spikes, its autocovariance nearly of
    low rank, so the Yule-Walker system is ill-conditioned.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    ks = rng.choice(np.arange(3, 70), count, replace=False)
    r = sum(np.cos(2 * np.pi * k * t / n + rng.uniform(0, 6)) for k in ks)
    return (r + floor * rng.standard_normal(n))[None]


# --------------------------------------------------------------------------- defects


def test_a_low_order_window_beside_a_high_order_one_is_judged_as_alone():
    # DEFECT: shape.py:106 each row's Yule-Walker system is solved at the batch's highest order
    # (shape._ar_filled takes max(order_max) + 1 lags; _levinson_aic factors the whole Toeplitz
    # matrix): a window of order 15 (150 samples) beside one of order 20 (4000 samples), its
    # residual a few lines over a floor far below, is judged 1e15 times noisier than alone.
    base = dict(kept=flat_kept, columns=5, fs=1000.0, bins=32, quiet=np.array([False]))
    short = NoiseRequest(lines_residual(9), frequencies_hz=[100.0], **base)  # 150 samples: order 15
    other = NoiseRequest(
        np.random.default_rng(0).standard_normal((1, 4000)), frequencies_hz=[100.0], **base
    )  # 4000 samples: order 20
    alone = local_noise_many([short])[0]
    together = local_noise_many([short, other])[0]
    assert_same(together, alone, what="beside a window of order 20")


def test_a_rows_shape_does_not_depend_on_a_row_of_higher_order_fitted_with_it():
    # DEFECT: shape.py:106 a row's AR filters depend on the other rows' highest orders
    # (_ar_filled's acov has max(order_max) + 1 lags for all; _levinson_aic factors each row's
    # Toeplitz matrix at that size, whose leading block differs in rounding, or fails Cholesky
    # and falls back to the clamped Levinson-Durbin, where its own block would not).
    r = lines_residual(9)[0]
    n = r.size
    p = np.abs(scipy.fft.rfft(r)) ** 2 / n
    ok = np.ones(p.size, dtype=bool)
    ok[0] = False
    ok[n // 2 :] = False
    m = 4000
    q = np.abs(scipy.fft.rfft(np.random.default_rng(0).standard_normal(m))) ** 2 / m
    ok_q = np.ones(q.size, dtype=bool)
    ok_q[0] = False
    ok_q[m // 2 :] = False
    power = np.ones((2, q.size))
    power[0, : p.size], power[1] = p, q
    valid = np.zeros((2, q.size), dtype=bool)
    valid[0, : p.size], valid[1] = ok, ok_q
    a_alone, d_alone, _ = shape.shape_fit(p[None], ok[None], 15)
    a_both, d_both, _ = shape.shape_fit(
        power, valid, np.array([15, 20]), np.array([p.size, q.size])
    )
    assert d_both[0] == pytest.approx(d_alone[0], abs=1e-12)
    np.testing.assert_allclose(a_both[0, :16], a_alone[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(
        shape.shape_eval(a_both[:1], d_both[:1], p.size),
        shape.shape_eval(a_alone, d_alone, p.size),
        rtol=1e-10,
    )


def _distorted_step():
    """A noise-free step of 180 samples (6 periods) whose output holds harmonics 2-12 unfitted."""
    fs, n, cycles = 1000.0, 180, 6
    rng = np.random.default_rng(11)
    f = cycles * fs / n
    t = np.arange(n) / fs
    u = np.sin(2 * np.pi * f * t)
    harmonics = rng.choice(np.arange(2, 13), int(rng.integers(5, 11)), replace=False)
    y = 10.0 + np.sin(2 * np.pi * f * t - 0.3)
    for h in harmonics:
        y = y + rng.uniform(0.05, 0.5) * np.sin(2 * np.pi * h * f * t + rng.uniform(0, 6))
    y = y + 10.0 ** rng.uniform(-16, -9) * rng.standard_normal(n)
    return t, u, {"tension": y}, f


def _long_step():
    fs = 1000.0
    t = np.arange(4000) / fs
    rng = np.random.default_rng(99)
    y = 10.0 + np.sin(2 * np.pi * 3.0 * t - 0.2) + 1e-3 * rng.standard_normal(t.size)
    return t, np.sin(2 * np.pi * 3.0 * t), {"tension": y}, 3.0


def test_a_steps_sigma_does_not_depend_on_the_sweep_it_is_estimated_in():
    # DEFECT: shape.py:106 (as above) seen through estimate_steps: a short step's sigma moves
    # (2e-5 relative) when a long step is in the same batch of BATCH_STEPS.
    s = EstimatorSettings(harmonics=1, drift_order=1)
    short, long = _distorted_step(), _long_step()
    clear_plans()
    alone = estimate_steps(*([x] for x in short), settings=s)[0]
    both = estimate_steps(*([a, b] for a, b in zip(long, short, strict=True)), settings=s)[1]
    assert both.values["tension"] == pytest.approx(alone.values["tension"], rel=1e-10)
    assert both.sigma["tension"] == pytest.approx(alone.sigma["tension"], rel=1e-10)
    np.testing.assert_allclose(both.covariance, alone.covariance, rtol=1e-10)


def _outcome(call):
    try:
        out = call()
    except Exception as e:  # noqa: BLE001 - the outcome is the comparison
        return type(e).__name__
    return [np.isfinite(x.spectrum).all() for x in out]


def test_a_window_left_with_no_valid_bin_fails_alike_in_a_batch_and_alone():
    # DEFECT (mended): shape.py:64 (minor) a window with no valid bin left failed alone, not
    # in a batch; gap_fill now checks its precondition, so both raise ValueError.
    # Alone a window whose bins are all dropped by the lines' test (a non-finite residual)
    # raises IndexError in shape.gap_fill, as the old code did; in a batch whose other
    # windows are refitted, gap_fill fills its rows from the neighbouring window's bins
    # (its precondition, a valid bin in every row, is not checked) and it comes back NaN.
    # Not reachable from the estimator, which fits only finite samples.
    base = dict(kept=flat_kept, columns=5, fs=1000.0, bins=32, quiet=np.zeros(2, dtype=bool))
    rng = np.random.default_rng(7)
    bad = rng.standard_normal((2, 1000))
    bad[:, 5] = np.inf
    q = NoiseRequest(bad, frequencies_hz=[20.0], **base)
    t = np.arange(3000) / 1000.0
    lined = rng.standard_normal((2, 3000)) + 50.0 * np.sin(2 * np.pi * 137.0 * t)  # refitted
    partner = NoiseRequest(lined, frequencies_hz=[20.0], **base)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # inf - inf in the spectrum
        alone = _outcome(lambda: local_noise_many([q])[0])
        together = _outcome(lambda: local_noise_many([partner, q])[1])
    assert alone == "ValueError"  # the old code raised IndexError: gap_fill now says why
    assert together == alone


# --------------------------------------------------------------------------- what holds


def _ar1(rng, n, a):
    e = rng.standard_normal(n + 300)
    y = np.empty_like(e)
    y[0] = e[0]
    for i in range(1, y.size):
        y[i] = a * y[i - 1] + e[i]
    return y[300:]


def _depleted(c: float):
    def kept(m):
        k = np.ones(m // 2 + 1)
        k[: max(2, int(c * m / 10))] = 0.3  # depleted bins near DC
        return k

    return kept


def _mixed_requests(seed: int, count: int):
    """Requests of every kind at once (well-conditioned noise: white, AR(1), 1/f^2, tone)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        n = int(rng.choice([16, 17, 30, 64, 100, 129, 150, 160, 199, 209, 210, 300, 640, 2500]))
        channels = int(rng.integers(1, 4))
        rows = []
        for _c in range(channels):
            kind = int(rng.integers(0, 4))
            if kind == 0:
                r = rng.standard_normal(n)
            elif kind == 1:
                r = _ar1(rng, n, 0.95)
            elif kind == 2:
                r = 0.1 * np.cumsum(rng.standard_normal(n)) + rng.standard_normal(n)
            else:
                r = rng.standard_normal(n) + 5.0 * np.sin(2 * np.pi * 0.123 * np.arange(n))
            rows.append(r * 10.0 ** rng.uniform(-6, 3))  # huge range between rows and windows
        fs = float(rng.choice([100.0, 1000.0, 2000.0, 333.3]))
        f0 = float(rng.uniform(0.5, fs / 12))
        kept = _depleted(float(rng.uniform(0.05, 0.3))) if rng.random() < 0.3 else flat_kept

        d = dict(
            residual=np.array(rows),
            kept=kept,
            columns=int(rng.integers(3, 15)),
            frequencies_hz=[f0] if rng.random() < 0.5 else [f0 * h for h in (1, 2, 3)],
            fs=fs,
            bins=int(rng.choice([8, 32, 64, 256])),
            quiet=rng.random(channels) < 0.25,
            finite_fraction=1.0 if rng.random() < 0.7 else float(rng.uniform(0.3, 1.0)),
            band_hz=None if rng.random() < 0.5 else float(rng.uniform(2 * f0, fs / 2)),
        )
        if rng.random() < 0.3:  # a shape from another window of the same noise
            first = local_noise(**d)[0]
            d["ar"], d["memory"] = first.ar, first.memory if rng.random() < 0.7 else None
            if d["ar"].size and rng.random() < 0.3:
                d["ar"] = d["ar"][:, : max(1, d["ar"].shape[1] // 2)]  # fewer taps than the batch
        out.append(d)
    return out


def test_mixed_windows_judged_together_equal_each_alone_and_the_old_model():
    """60 windows of 16-2500 samples, 1-3 channels, quiet ones anywhere, every option."""
    old = old_noise()
    requests = _mixed_requests(1, 60)
    together = local_noise_many([NoiseRequest(**d) for d in requests])
    assert len(together) == len(requests)
    for i, (d, got) in enumerate(zip(requests, together, strict=True)):
        alone = local_noise(**d)
        assert_same(got, alone, what=f"batch vs alone, window {i}")
        assert_same(alone, old.local_noise(**d), rtol=1e-10, what=f"new vs old, window {i}")
    # every window beside itself reversed, and a batch of one, are the same again
    backwards = local_noise_many([NoiseRequest(**d) for d in requests[::-1]])[::-1]
    for i, (a, b) in enumerate(zip(backwards, together, strict=True)):
        assert_same(a, b, rtol=1e-12, what=f"reversed, window {i}")


def _edge_requests():
    rng = np.random.default_rng(5)
    base = dict(kept=flat_kept, columns=5, fs=1000.0, bins=32, frequencies_hz=[20.0, 40.0])

    def req(residual, quiet=None, **kw):
        residual = np.atleast_2d(residual)
        q = np.zeros(residual.shape[0], bool) if quiet is None else np.asarray(quiet)
        return {**base, "residual": residual, "quiet": q, **kw}

    white = rng.standard_normal((2, 1000))
    return {
        "exact zeros": req(np.zeros((2, 1000))),
        "a zero channel": req(np.vstack([np.zeros(1000), rng.standard_normal(1000)])),
        "constant": req(np.ones((2, 1000))),
        "16 samples": req(rng.standard_normal((2, 16))),
        "15 samples (white)": req(rng.standard_normal((2, 15))),
        "under 4 bins in the band": req(white, band_hz=3.0),
        "under 64 bins (flat)": req(rng.standard_normal((2, 100))),
        "all quiet": req(white, quiet=[True, True]),
        "quiet first of 3": req(rng.standard_normal((3, 1000)), quiet=[True, False, False]),
        "quiet last of 3": req(rng.standard_normal((3, 1000)), quiet=[False, False, True]),
        "f above the band": req(
            rng.standard_normal((2, 3000)), frequencies_hz=[400.0, 800.0], band_hz=50.0
        ),
        "f at 0 and Nyquist": req(white, frequencies_hz=[0.0, 500.0]),
        "more bins than valid": req(white, bins=100000),
        "bins 1": req(white, bins=1),
        "half kept": req(white, kept=lambda m: np.full(m // 2 + 1, 0.4)),
        "memory wrong size": req(
            white, ar=np.array([[1, -0.5], [1, 0.3]]), memory=np.ones(3) * 0.2
        ),
        "memory None": req(white, ar=np.array([[1, -0.5], [1, 0.3]])),
        "ar of 41 taps": req(
            white,
            ar=np.hstack([np.ones((2, 1)), 0.01 * rng.standard_normal((2, 40))]),
            memory=np.array([0.3, 0.2]),
        ),
        "ar of 1 tap": req(white, ar=np.ones((2, 1)), memory=np.array([0.5, 0.0])),
        "ar of other rows": req(white, ar=np.ones((3, 2))),
        "finite fraction 0": req(white, finite_fraction=0.0),
        "tiny": req(1e-300 * white),
        "huge": req(1e150 * white),
        "other fs": req(white, fs=123.4),
    }


@pytest.mark.parametrize("partner_seed", [0, 1])
def test_edge_windows_beside_ordinary_ones_are_judged_as_alone_and_as_before(partner_seed):
    old = old_noise()
    edges = _edge_requests()
    rng = np.random.default_rng(partner_seed)
    ordinary = [
        dict(
            residual=rng.standard_normal((2, n)) * np.array([[1.0], [1e4]]),
            kept=flat_kept,
            columns=7,
            frequencies_hz=[20.0, 40.0],
            fs=1000.0,
            bins=64,
            quiet=np.zeros(2, bool),
        )
        for n in (150, 4000)
    ]
    names = list(edges)
    batch = [NoiseRequest(**d) for d in [ordinary[0], *edges.values(), ordinary[1]]]
    together = local_noise_many(batch)
    for name, got in zip(names, together[1:-1], strict=True):
        alone = local_noise(**edges[name])
        assert_same(got, alone, what=name)
        assert_same(alone, old.local_noise(**edges[name]), what=f"{name} vs old")
    for d, got in zip(ordinary, (together[0], together[-1]), strict=True):
        assert_same(got, local_noise(**d), what="ordinary")
    assert local_noise_many([]) == []


FS = 2000.0


def _sweep(count: int, seed: int):
    """Steps of every path: tested, too short to test, gappy, jittered, a noisy command, 1/f^2."""
    rng = np.random.default_rng(seed)
    t_, u_, y_, f_ = [], [], [], []
    for k in range(count):
        f = float(rng.uniform(2.0, 150.0))
        n = int(rng.choice([120, 200, 400, 1200, 3000]))
        t = np.arange(n) / FS + rng.uniform(0.0, 10.0)
        u = 0.02 * np.cos(2 * np.pi * f * t)
        e = 0.05 * rng.standard_normal(n)
        if k % 5 == 1:
            e = 0.1 * np.cumsum(e)
        y = 40.0 + np.real((300 - 50j) * 0.02 * np.exp(2j * np.pi * f * t)) + e
        p = np.real((1e-3 + 2e-4j) * 0.02 * np.exp(2j * np.pi * f * t))
        p = p + 1e-6 * rng.standard_normal(n)
        if k % 7 == 3:
            y[rng.choice(n, n // 20, replace=False)] = np.nan
        if k % 11 == 4:
            t = t + rng.normal(0.0, 2e-5, n)
        if k % 13 == 6:
            u = u + 1e-4 * rng.standard_normal(n)
        t_.append(t)
        u_.append(u)
        y_.append({"tension": y, "position": p})
        f_.append(f)
    return t_, u_, y_, f_


def _assert_estimates(got, want, rel=1e-12):
    assert len(got) == len(want)
    for i, (a, b) in enumerate(zip(got, want, strict=True)):
        assert a.flags == b.flags, i
        assert (a.n_used, a.window_start_s, a.window_stop_s) == (
            b.n_used,
            b.window_start_s,
            b.window_stop_s,
        ), i
        for name in b.values:
            for x, y in ((a.values, b.values), (a.sigma, b.sigma), (a.thd_pct, b.thd_pct)):
                assert x[name] == pytest.approx(y[name], rel=rel, abs=1e-300, nan_ok=True), (
                    i,
                    name,
                )
        if b.covariance.size and np.isfinite(b.covariance).any():
            scale = np.nanmax(np.abs(b.covariance))
            np.testing.assert_allclose(a.covariance, b.covariance, rtol=0, atol=rel * scale)
        else:
            np.testing.assert_array_equal(a.covariance, b.covariance)


def test_a_sweep_of_more_than_a_batch_equals_the_old_estimator_and_each_step_alone():
    """70 steps (3 batches of BATCH_STEPS) of every path, against the old estimator."""
    assert new_estimator.BATCH_STEPS == 32
    sweep = _sweep(70, 11)
    clear_plans()
    together = estimate_steps(*sweep)
    clear_plans()
    _assert_estimates(together, old_estimator().estimate_steps(*sweep))
    for k in (0, 3, 31, 32, 33, 64, 69):  # each side of the batches' edges
        one = estimate_step(*(c[k] for c in sweep))
        _assert_estimates([together[k]], [one])
    assert any("nan" in e.flags["tension"] for e in together)
    assert estimate_steps([], [], [], []) == []


def test_an_error_in_one_step_of_a_sweep_propagates_as_before(monkeypatch):
    """A step that raises after its noise is judged: the sweep raises it, as the old one did."""
    sweep = _sweep(40, 3)
    target = sweep[3][35]
    old = old_estimator()
    for module in (new_estimator, old):
        real = module.clipped_rows

        def boom(rows, omega, fs, real=real):
            if omega == pytest.approx(2 * np.pi * target, rel=1e-15):
                raise FloatingPointError("step 35")
            return real(rows, omega, fs)

        monkeypatch.setattr(module, "clipped_rows", boom)
        with pytest.raises(FloatingPointError, match="step 35"):
            module.estimate_steps(*sweep)
    # a step that raises before its first noise request (here: in its first window's
    # fit) among steps that already asked: the same error
    sweep_ok = _sweep(5, 4)
    for module in (new_estimator, old):
        real_fits = module.steady.nested_fits

        def fail_fits(p, y, real=real_fits):
            if p.basis.x.shape[1] == 3000:
                raise FloatingPointError("first phase")
            return real(p, y)

        monkeypatch.setattr(module.steady, "nested_fits", fail_fits)
        with pytest.raises(FloatingPointError, match="first phase"):
            module.estimate_steps(*sweep_ok)
        monkeypatch.setattr(module.steady, "nested_fits", real_fits)


def test_the_noise_module_keeps_its_interface():
    """local_noise is a batch of one; a request's defaults are local_noise's."""
    rng = np.random.default_rng(2)
    r = rng.standard_normal((2, 2000))
    q = NoiseRequest(r, flat_kept, 5, [10.0], 1000.0, 64, np.zeros(2, bool))
    assert (q.finite_fraction, q.ar, q.memory, q.band_hz) == (1.0, None, None, None)
    assert_same(
        local_noise_many([q])[0],
        noise.local_noise(r, flat_kept, 5, [10.0], 1000.0, 64, np.zeros(2, bool)),
        rtol=0,
    )
