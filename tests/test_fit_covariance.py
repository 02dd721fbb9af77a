"""The fit weights each step by its joint covariance: intervals hold when the errors correlate.

A measured command makes one step's tension and position errors correlate:
``dH = (dY - H dU) / U`` for both, with the same ``dU``. The truth, its
Jacobian and every covariance here come from this file and from
``oracles.direct_solve`` (the paper's 2x2 solve), sharing no code with the fit.

The check is first-order exact rather than sampled: at the truth, with data
equal to the model (so no reduced chi-square scaling), the fit's standard
errors must equal the generalised-least-squares standard deviations
``sqrt(diag((J^T C^-1 J)^-1))`` that the oracle computes from the same
covariances, within 3 %. Its power: weights that ignore the cross terms
(each point's own 2 x 2 only) would report ``sqrt(diag((J^T W J)^-1))``,
which the oracle shows to differ from the GLS value by 20-80 % for every
structural parameter at a correlation of 0.85, and to misstate the diagonal
fit's own sampling spread (the sandwich) by up to 27 % (the delay): the test
fails for any such weighting. A sampled Monte Carlo of interval coverage
with noisy, correlated data is ``scripts/mc_coverage.py --correlated``.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import measured_frf
from oracles import direct_solve

from sysid_jms.acquisition import SimulatedRig
from sysid_jms.fit import DEFAULT_FREE, fit
from sysid_jms.frf import FrequencyResponse, read_frf, write_frf
from sysid_jms.model import preset

TRUTH = SimulatedRig().specimen
F_HZ = np.geomspace(1.0, 80.0, 24)
SU = 0.01  # command noise relative to the command phasor
SENSOR_SHARE = 0.15  # share of each output's error variance from its own sensor: corr ~0.85


def real_block(c):
    """(Re, Im) covariance of two circular complex errors with E[z1 conj(z2)] = c."""
    return np.array([[c.real, -c.imag], [c.imag, c.real]]) / 2.0


def step_covariances(alpha):
    """Per step: the responses and the 4 x 4 covariance of (Re t, Im t, Re p, Im p)."""
    h = direct_solve(TRUTH, F_HZ, alpha)
    ht, hp = h["tension"], h["position"]
    var_t = np.abs(ht) ** 2 * SU**2 / (1 - SENSOR_SHARE)
    var_p = np.abs(hp) ** 2 * SU**2 / (1 - SENSOR_SHARE)
    cross = ht * np.conj(hp) * SU**2
    cov = np.zeros((F_HZ.size, 4, 4))
    for k in range(F_HZ.size):
        cov[k, :2, :2] = real_block(var_t[k])
        cov[k, 2:, 2:] = real_block(var_p[k])
        cov[k, :2, 2:] = real_block(cross[k])
        cov[k, 2:, :2] = real_block(cross[k]).T
    return ht, hp, cov


def frfs_of(alpha, ht, hp, cov, *, cross=True):
    """The two FRF records of one sweep, with their covariances."""
    out = []
    for name, value, own, other, xc in (
        ("tension", ht, cov[:, :2, :2], "position", cov[:, :2, 2:]),
        ("position", hp, cov[:, 2:, 2:], "tension", cov[:, 2:, :2]),
    ):
        sigma = np.sqrt(own[:, 0, 0] + own[:, 1, 1])
        out.append(
            measured_frf(
                f"a{alpha:g}",
                alpha,
                name,
                F_HZ,
                value,
                sigma,
                snr_db=np.zeros(F_HZ.size),
                covariance=own,
                cross_covariance={other: xc} if cross else {},
            )
        )
    return out


def oracle_jacobian(alpha):
    """d(Re t, Im t, Re p, Im p) / d(relative parameter), per step: (steps, 4, free)."""
    cols = []
    for name in DEFAULT_FREE:
        x = getattr(TRUTH, name)
        d = 1e-6 * x
        up = direct_solve(TRUTH.replace(**{name: x + d}), F_HZ, alpha)
        down = direct_solve(TRUTH.replace(**{name: x - d}), F_HZ, alpha)
        g = {o: (up[o] - down[o]) / (2 * d) * x for o in ("tension", "position")}
        cols.append(
            np.stack(
                [g["tension"].real, g["tension"].imag, g["position"].real, g["position"].imag],
                axis=1,
            )
        )
    return np.stack(cols, axis=2)


def oracle_sd():
    """GLS sd, the diagonal weighting's reported sd and its true (sandwich) sd, relative."""
    info = np.zeros((len(DEFAULT_FREE),) * 2)
    a = np.zeros_like(info)
    b = np.zeros_like(info)
    for alpha in (0.0, 1.5):
        _, _, cov = step_covariances(alpha)
        jac = oracle_jacobian(alpha)
        for j, c in zip(jac, cov, strict=True):
            info += j.T @ np.linalg.solve(c, j)
            w = np.diag(1.0 / np.diag(c))
            a += j.T @ w @ j
            b += j.T @ w @ c @ w @ j
    a_inv = np.linalg.inv(a)
    return (
        np.sqrt(np.diag(np.linalg.inv(info))),
        np.sqrt(np.diag(a_inv)),
        np.sqrt(np.diag(a_inv @ b @ a_inv)),
    )


def noise_free(*, cross=True):
    out = []
    for alpha in (0.0, 1.5):
        ht, hp, cov = step_covariances(alpha)
        out += frfs_of(alpha, ht, hp, cov, cross=cross)
    return out


def relative_stderr(result):
    return np.array([result.parameters[n].stderr / getattr(TRUTH, n) for n in DEFAULT_FREE])


def test_the_oracle_shows_that_cross_terms_matter():
    gls, diag_reported, diag_true = oracle_sd()
    assert np.max(np.abs(diag_reported / gls - 1)) > 0.2  # ignoring them misstates the sd
    assert np.max(np.abs(diag_true / diag_reported - 1)) > 0.2  # and the diagonal fit's own


def test_fit_stderr_is_the_generalised_least_squares_sd():
    gls, diag_reported, _ = oracle_sd()
    res = fit(noise_free(), start=preset("damped"))
    assert res.statistics.redchi < 1e-3  # at the truth: no scaling by it
    np.testing.assert_allclose(relative_stderr(res), gls, rtol=0.03)
    # without the cross terms the same code gives the diagonal weighting's (wrong) sd
    plain = fit(noise_free(cross=False), start=preset("damped"))
    np.testing.assert_allclose(relative_stderr(plain), diag_reported, rtol=0.03)


@pytest.mark.parametrize("suffix", [".csv", ".h5"])
def test_the_covariances_survive_the_frf_files(tmp_path, suffix):
    frfs = noise_free()
    path = write_frf(frfs, tmp_path / f"frf{suffix}")
    back = read_frf(path)
    assert [(f.dataset, f.output) for f in back] == [(f.dataset, f.output) for f in frfs]
    for a, b in zip(frfs, back, strict=True):
        np.testing.assert_array_equal(a.covariance, b.covariance)
        assert set(a.cross_covariance) == set(b.cross_covariance)
        for k in a.cross_covariance:
            np.testing.assert_array_equal(a.cross_covariance[k], b.cross_covariance[k])
    res = fit(back, start=preset("damped"))
    np.testing.assert_allclose(relative_stderr(res), oracle_sd()[0], rtol=0.03)


def test_noisy_correlated_data_give_intervals_that_cover():
    """A small sampled check: 12 fits, 108 intervals, of which 95 % should cover.

    Binomial sd of the coverage 2.1 %: the bound 0.85 is missed by an honest
    fit with probability below 0.001. It catches gross failures only (e.g.
    intervals half as wide as they should be: coverage ~66 %, caught with
    probability above 0.99); the calibration itself is the exact test above.
    """
    rng = np.random.default_rng(7)
    hits = total = 0
    for _ in range(12):
        frfs = []
        for alpha in (0.0, 1.5):
            ht, hp, cov = step_covariances(alpha)
            chol = np.linalg.cholesky(cov)
            e = np.einsum("kij,kj->ki", chol, rng.standard_normal((F_HZ.size, 4)))
            frfs += frfs_of(alpha, ht + e[:, 0] + 1j * e[:, 1], hp + e[:, 2] + 1j * e[:, 3], cov)
        res = fit(frfs, start=preset("damped"))
        for name in DEFAULT_FREE:
            lo, hi = res.parameters[name].ci95
            hits += lo <= getattr(TRUTH, name) <= hi
            total += 1
    assert hits / total >= 0.85, hits / total


def dense_chi2(frfs, e):
    """``e^T C^-1 e`` with C built here: each point's 2 x 2, and its step partner's cross."""
    offsets = np.cumsum([0] + [2 * len(f) for f in frfs])
    n = int(offsets[-1])
    c = np.zeros((n, n))

    def parts(i, k):
        return [offsets[i] + k, offsets[i] + len(frfs[i]) + k]

    for i, f in enumerate(frfs):
        for k in range(len(f)):
            c[np.ix_(parts(i, k), parts(i, k))] = f.covariance[k]
            for j, g in enumerate(frfs):
                if j == i or g.dataset != f.dataset or g.output not in f.cross_covariance:
                    continue
                for q in np.flatnonzero(g.step == f.step[k]):
                    c[np.ix_(parts(i, k), parts(j, q))] = f.cross_covariance[g.output][k]
    return float(e @ np.linalg.solve(c, e))


def test_the_whitening_is_the_dense_generalised_least_squares():
    """Against a dense covariance built here, with points missing and shuffled per output."""
    from sysid_jms.fit.weights import whitening

    frfs = noise_free()
    keep_t = np.ones(F_HZ.size, bool)
    keep_t[[3, 10]] = False  # two tension points flagged: their position partners stand alone
    order = np.random.default_rng(3).permutation(F_HZ.size)
    frfs[0] = frfs[0].select(keep_t)
    frfs[1] = frfs[1].select(np.ones(F_HZ.size, bool))
    shuffled = [frfs[3], frfs[0], frfs[2], frfs[1]]
    first = shuffled[0]
    arrays = {
        k: v[order] for k, v in first.__dict__.items() if isinstance(v, np.ndarray)
    }  # every per-point array, in a new order
    shuffled[0] = FrequencyResponse(
        **{
            **first.__dict__,
            **arrays,
            "flags": tuple(first.flags[i] for i in order),
            "cross_covariance": {k: v[order] for k, v in first.cross_covariance.items()},
        }
    )
    w = whitening(shuffled)
    e = np.random.default_rng(4).standard_normal(sum(2 * len(f) for f in shuffled))
    e *= np.concatenate([np.tile(f.sigma, 2) for f in shuffled])
    assert np.sum(w.apply(e) ** 2) == pytest.approx(dense_chi2(shuffled, e), rel=1e-9)
    assert w.n_cross == 2 * F_HZ.size - 2


def test_pairs_that_cannot_be_told_apart_or_trusted_are_not_joined(tmp_path, capsys):
    """Two sweeps of one name pair nothing; forged cross terms or a zero part do not crash."""
    from sysid_jms.cli import main
    from sysid_jms.fit.weights import whitening

    frfs = noise_free()
    assert whitening(frfs[:2] + frfs[:2]).n_cross == 0  # which tension goes with which position?
    forged = list(frfs)
    cross = np.array(forged[0].cross_covariance["position"])
    cross[5, 0, 0] = 1e300  # beyond what the variances allow
    forged[0] = FrequencyResponse(**{**forged[0].__dict__, "cross_covariance": {"position": cross}})
    cov = np.array(forged[2].covariance)
    cov[4] = [[cov[4, 0, 0] + cov[4, 1, 1], 0.0], [0.0, 0.0]]  # one part of zero variance
    forged[2] = FrequencyResponse(**{**forged[2].__dict__, "covariance": cov})
    # both steps lose their cross terms (the zero part leaves its partner's none to share)
    assert whitening(forged).n_cross == 2 * F_HZ.size - 2
    path = write_frf(forged, tmp_path / "forged.csv")
    assert main(["fit", str(path), "--out", str(tmp_path / "FIT.json")]) == 0
    assert "Traceback" not in capsys.readouterr().err
