"""Shared test helpers: protocol text builders and phasor estimates with known noise."""

from __future__ import annotations

import contextlib
import signal
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
PROTOCOLS = ROOT / "protocols"

BASE_PROTOCOL = """
name = "test"
sample_rate_hz = 2000.0
alpha = {alpha}
pretension_n = {pretension}

[frequencies]
spacing = "list"
values_hz = {freqs}
snap = true

[timing]
settle_cycles = 3
settle_min_s = 0.2
settle_auto = {settle_auto}
measure_cycles = 5
measure_min_s = 0.5
ramp_s = 0.05

[amplitude]
mode = "tension"
tension_n = {tension}
max_command_mps = 0.1

[limits]
max_tension_n = {max_tension}
min_tension_n = {min_tension}
max_velocity_mps = 0.3
max_displacement_m = 0.02

[nominal]
preset = "damped"
"""


def protocol_text(**overrides):
    values = dict(
        alpha=1.5,
        pretension=40.0,
        freqs="[3.0, 11.0, 30.0]",
        settle_auto="true",
        tension=5.0,
        max_tension=100.0,
        min_tension=5.0,
    )
    values.update(overrides)
    return BASE_PROTOCOL.format(**values)


def phasor(t, y, freq_hz):
    """Least-squares fundamental phasor of y (cos - j sin convention), with DC and drift."""
    w = 2 * np.pi * freq_hz
    basis = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t), t - t.mean()])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return coef[0] - 1j * coef[1]


class Hang(BaseException):  # noqa: N818 - not an Exception: no handler in the code under test eats it
    """Raised by :func:`bounded` when a block runs longer than it may."""


@contextlib.contextmanager
def bounded(seconds=30):
    """Fail instead of hanging: raise Hang if the block takes longer than ``seconds``."""

    def expire(*_):
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def measured_frf(dataset, alpha, output, frequency_hz, value, sigma, **extra):
    """An FRF record as an estimate gives it (no flags, one step per point), from arrays."""
    from sysid_jms.frf import FrequencyResponse

    n = len(frequency_hz)
    fields = dict(
        snr_db=20 * np.log10(np.abs(value) / sigma),
        thd_pct=np.zeros(n),
        n_used=np.full(n, 4000),
        flags=((),) * n,
        step=np.arange(n),
        window_start_s=np.zeros(n),
        window_stop_s=np.full(n, 2.0),
    )
    fields.update(extra)
    return FrequencyResponse(
        dataset=dataset,
        alpha=alpha,
        output=output,
        frequency_hz=frequency_hz,
        value=value,
        sigma=sigma,
        **fields,
    )


def empty_report_figures(monkeypatch, figsize: tuple[float, float] = (7.5, 3)) -> None:
    """Draw the report's figures empty (its captions and tables stay): quick to render.

    For tests that check a report's text, tables or pages, not its figures
    (tests/test_report.py looks at the figures).
    """
    import dataclasses

    from matplotlib.figure import Figure

    from sysid_jms.report import render

    def emptied(real):
        def empty(*args, **kw):
            return [
                dataclasses.replace(b, figure=Figure(figsize=figsize)) if b.figure else b
                for b in real(*args, **kw)
            ]

        return empty

    monkeypatch.setattr(render, "build_document", emptied(render.build_document))
    monkeypatch.setattr(render, "angle_blocks", emptied(render.angle_blocks))


def smoke_writer(path, seed=2):
    """A new archive of the smoke protocol at ``path``, its first step written.

    Returns (writer, sequence, rig, the first step's recording).
    """
    from sysid_jms.acquisition import SimulatedRig
    from sysid_jms.archive import ArchiveWriter
    from sysid_jms.excitation import build_sequence, load_protocol

    protocol = load_protocol(PROTOCOLS / "smoke.toml")
    seq = build_sequence(protocol)
    rig = SimulatedRig(seed=seed)
    w = ArchiveWriter.create(
        path, protocol=protocol, n_steps=len(seq.steps), rig_description={}, seed=seed
    )
    first = rig.play(seq, 0)
    w.write_step(seq.steps[0], first)
    return w, seq, rig, first
