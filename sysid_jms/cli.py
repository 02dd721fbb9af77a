"""The ``sysid-jms`` command line: it parses, calls the library, and prints.

Exit codes: 0 success; 1 ``refit`` finished but some archives failed (summary.csv
says which and why); 2 bad input (any :class:`~sysid_jms.exceptions.SysidError`
or usage error, a numeric option out of its range included: one line
``error: <message>`` on stderr); 3 the rig stopped the sweep (a safety abort or
a lost rig; the archive keeps every completed step); 4 a live sweep completed,
but with dropped or late samples (one ``timing:`` line says how many);
130 interrupted (Ctrl-C): one line says what was kept and how to continue.
Nothing else is caught, so a real bug still shows its traceback.

It answers at once: only click is imported up front; rich, numpy and the
library's stages are imported by the commands that use them.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Collection, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from .exceptions import (
    ArchiveError,
    InputFileError,
    ParameterError,
    RigError,
    SysidError,
)

if TYPE_CHECKING:
    from rich.console import Console

    from .acquisition import Recording, TimingTally
    from .fit import FitResult
    from .model import PoleZeroAnalysis

__all__ = ["EXIT_INTERRUPTED", "EXIT_TIMING", "cli", "console_main", "main"]

#: Exit code of a live sweep that completed with dropped or late samples.
EXIT_TIMING = 4
#: Exit code after Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_INTERRUPTED = 130

#: The largest seed: seeds are stored as int64 archive attributes (``run`` checks
#: seed + i for its protocols too).
_MAX_SEED = 2**63 - 1
_SEED = click.IntRange(min=0, max=_MAX_SEED)


class _Finite(click.FloatRange):
    """A float option within a closed range; NaN and infinities are refused."""

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        """Return the value as a float, or fail (exit 2) naming the range."""
        if isinstance(value, str) and "_" in value:  # float() takes 1_0: a typo must not pass
            self.fail(f"{value!r} is not a number", param, ctx)
        number = click.FloatRange.convert(self, value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{number!r} is not a finite number", param, ctx)
        return number


class _Tolerance(click.ParamType):
    """``NAME=30%`` or ``NAME=0.3``: a fixed parameter's relative standard uncertainty."""

    name = "NAME=PCT%"

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        """Return (name, relative uncertainty), or fail (exit 2) naming what is wrong."""
        if isinstance(value, tuple):
            return value
        name, sep, text = str(value).partition("=")
        text = text.strip()
        if "_" in text:  # float() takes 1_0; a typo here must not pass for 10
            text = "?"
        try:
            number = float(text[:-1]) / 100.0 if text.endswith("%") else float(text)
        except ValueError:
            number = math.nan
        if not sep or not name.strip() or not (math.isfinite(number) and 0 <= number <= 10):
            self.fail(
                f"{value!r}: expected NAME=PCT% (e.g. k_lc=30%) or NAME=FRACTION, 0-1000 %",
                param,
                ctx,
            )
        return name.strip(), number


_tolerance_option = click.option(
    "--tolerance",
    "tolerances",
    multiple=True,
    type=_Tolerance(),
    help="How well a fixed parameter is known, as a relative standard uncertainty "
    "(k_lc=30%); carried into every interval. Default k_lc 20 %, c_lc 100 %; repeatable.",
)


class _Alpha(_Finite):
    """A decoupling gain: 0 to the largest a protocol accepts (docs/protocols.md)."""

    def __init__(self) -> None:
        super().__init__(min=0.0, max=None)

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        """Return the gain as a float, or fail (exit 2) naming the range."""
        from .excitation.protocol import MAX_ALPHA  # with numpy: not for --help

        self.max = MAX_ALPHA
        return super().convert(value, param, ctx)


_ALPHA = _Alpha()


class _ReportPath(click.Path):
    """A report to write: its suffix, .html or .pdf, says which."""

    name = "report.html|report.pdf"

    def __init__(self) -> None:
        super().__init__(dir_okay=False)

    def convert(self, value: Any, param: Any, ctx: Any) -> Any:
        """Return the path, or fail (exit 2, nothing written) on any other suffix."""
        suffix = Path(str(value)).suffix.lower()
        if suffix not in (".html", ".pdf"):
            self.fail(f"{value!r}: a report is .html or .pdf, not {suffix or 'no suffix'!r}")
        return super().convert(value, param, ctx)


class _Interrupted(click.ClickException):
    """Ctrl-C: what was kept, and how to continue (exit 130)."""

    exit_code = EXIT_INTERRUPTED


def _console() -> Console:
    """Return a console for tables: the terminal's width, else $COLUMNS, else 120 columns."""
    from rich.console import Console

    wide = sys.stdout.isatty() or os.environ.get("COLUMNS", "").isdigit()
    return Console() if wide else Console(width=120)


def _progress_options() -> dict[str, Any]:
    """Return where progress bars go: stderr, on a terminal only.

    Never into a log or a pipe, where an error must stay the one line on stderr.
    """
    from rich.console import Console

    console = Console(stderr=True)
    return {"console": console, "disable": not console.is_terminal}


@contextmanager
def _busy(text: str) -> Iterator[Any]:
    """Show a spinner with ``text`` on stderr (a terminal only) while a phase runs."""
    from rich.console import Console

    console = Console(stderr=True)
    if not console.is_terminal:
        yield None
        return
    with console.status(text) as status:
        yield status


def _out_option(help_text: str, *, folder: bool = False) -> Any:
    """Return the ``--out`` option every writing command takes (a file, or a folder)."""
    kind = click.Path(file_okay=not folder, dir_okay=folder)
    return click.option("--out", "out", required=True, type=kind, help=help_text)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="sysid_jms", prog_name="sysid-jms")
def cli() -> None:
    """Identify the dynamics of tendon-driven joint motion simulators."""


@cli.command("model")
@click.option(
    "--alpha",
    type=_ALPHA,
    default=0.0,
    show_default=True,
    help="Decoupling gain (x_AG = alpha x_ANT), 0 to 5; 0 is dedicated control.",
)
@click.option(
    "--preset", "preset_name", default=None, help="Parameter preset: table1 (default) or damped."
)
@click.option(
    "--params",
    "params_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="TOML or JSON file with the parameters (a FIT.json works too).",
)
@click.option(
    "--set",
    "assignments",
    multiple=True,
    metavar="NAME=VALUE",
    help="Override one parameter (SI units); repeatable.",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of tables.")
def model_command(
    alpha: float,
    preset_name: str | None,
    params_file: str | None,
    assignments: tuple[str, ...],
    as_json: bool,
) -> None:
    """Poles, zeros and the paper's approximations of the AA model."""
    from .model import analyse, load_parameters, parse_assignment, preset

    if preset_name is not None and params_file is not None:
        raise ParameterError("give either --preset or --params, not both")
    params = load_parameters(params_file) if params_file else preset(preset_name or "table1")
    if assignments:
        params = params.replace(**dict(parse_assignment(a) for a in assignments))
    analysis = analyse(params, alpha=alpha)
    if as_json:
        click.echo(json.dumps(analysis.to_dict(), indent=2, allow_nan=False))
    else:
        _print_analysis(analysis)


@cli.command("excitation")
@click.argument("protocol_file", metavar="PROTOCOL", type=click.Path(dir_okay=False))
@_out_option("CSV file to write (refuses to overwrite).")
def excitation_command(protocol_file: str, out: str) -> None:
    """Write a protocol's command sequence as CSV for a lab's own controller."""
    from ._files import write_with
    from .excitation import build_sequence, load_protocol

    with _busy(f"writing {out}"):
        sequence = build_sequence(load_protocol(protocol_file))
        write_with(out, sequence.write_csv, text=True)
    click.echo(
        f"{out}: {len(sequence.steps)} steps, {sequence.n_samples} samples, "
        f"{sequence.total_duration_s:.1f} s at {sequence.sample_rate_hz:g} Hz"
    )


@cli.command("sweep")
@click.argument("protocol_file", metavar="PROTOCOL", type=click.Path(dir_okay=False))
@_out_option("Archive to write (HDF5); never overwritten.")
@click.option(
    "--seed",
    type=_SEED,
    default=None,
    help="Seed of the simulated rig, 0 to 2**63-1 (default 0; a resume uses the archive's).",
)
@click.option("--resume", is_flag=True, help="Continue an incomplete archive.")
@click.option(
    "--rig",
    "rig_name",
    default=None,
    metavar="sim|sim-elbow|lsl[:NAME]",
    help="Override the protocol's rig.",
)
@click.option(
    "--speed",
    type=_Finite(min=0.1, max=1e6),
    default=None,
    help="Simulated rig only: play at most this many times real time, 0.1 to 1e6 "
    "(default: no limit).",
)
def sweep_command(
    protocol_file: str,
    out: str,
    seed: int | None,
    resume: bool,
    rig_name: str | None,
    speed: float | None,
) -> int:
    """Run an identification sweep and archive every step as it completes.

    Exit 4 if a live sweep completed with dropped or late samples (a ``timing:`` line).
    """
    from .acquisition import open_rig
    from .archive import read_info, record_sweep
    from .excitation import load_protocol
    from .frf.dwell import dwell_rule_for

    with _StepProgress(Path(protocol_file).stem, out) as progress:
        progress.phase("starting: reading the protocol, preparing the rig")
        protocol = load_protocol(protocol_file)
        progress.name = protocol.name
        if resume:
            recorded = read_info(out).seed
            if seed is not None and recorded is not None and seed != recorded:
                raise ArchiveError(f"{out!r} was recorded with --seed {recorded}, not {seed}")
            seed = recorded
        seed = 0 if seed is None else seed
        with (
            open_rig(protocol.rig, override=rig_name, seed=seed, speed=speed) as rig,
            _resume_hint(ArchiveError, resume, "use --resume to continue an incomplete archive"),
        ):
            record_sweep(
                protocol,
                out,
                rig=rig,
                seed=seed,
                resume=resume,
                on_step=progress.step,
                on_start=progress.start,
                dwell_rule=dwell_rule_for(protocol),
            )
    info = read_info(out)
    click.echo(f"{out}: complete, {len(info.steps)} steps, seed {info.seed}")
    if protocol.timing.adaptive:
        click.echo(_dwell_line(info))
    return progress.timing_code()


def _dwell_line(info: Any) -> str:
    """Say how long an adaptive sweep measured against its plan, and why its steps stopped."""
    planned = sum(s.dwell_planned_s for s in info.steps)
    used = sum(s.dwell_s for s in info.steps)
    stops = {
        k: sum(s.dwell_stop == k for s in info.steps) for k in ("target", "flagged", "max_dwell")
    }
    return (
        f"adaptive dwell: measured {used:.1f} s against {planned:.1f} s planned; "
        f"{stops['target']} step(s) reached the target, {stops['max_dwell']} the maximum dwell, "
        f"{stops['flagged']} stopped early as flagged"
    )


@contextmanager
def _resume_hint(error: type[SysidError], resume: bool, hint: str) -> Iterator[None]:
    """Add the CLI's hint to the library's refusal (an ``error``) to use an output that exists."""
    try:
        yield
    except error as exc:
        message = str(exc)
        refused = "already exists" in message or "not empty" in message
        if resume or not refused or "--resume" in message:
            raise
        raise type(exc)(f"{message} ({hint})") from None


class _StepProgress:
    """What a sweep (or a run) is doing, on stderr: a spinner per phase, a bar per sweep.

    It also counts the steps kept, for the line Ctrl-C prints (it turns the
    KeyboardInterrupt into :class:`_Interrupted`, once the rig has ramped down
    and the archive is closed), and the rig's timing problems
    (:class:`~sysid_jms.acquisition.TimingTally`). ``out`` is the archive, or
    with ``folder`` the run's folder.
    """

    def __init__(self, name: str, out: str, *, folder: bool = False) -> None:
        from .acquisition.timing import TimingTally

        self.name = name
        self.out = out
        self.folder = folder
        self.timing: TimingTally = TimingTally()
        self.done: int | None = None
        self.total = 0
        self.doing = ""
        self._progress: Any = None
        self._task: Any = None
        self._status: Any = None

    def __enter__(self) -> _StepProgress:
        return self

    def __exit__(self, kind: type[BaseException] | None, *exc: object) -> None:
        self._stop()
        if kind is not None and issubclass(kind, KeyboardInterrupt):
            raise _Interrupted(self.interrupted()) from None

    def timing_code(self) -> int:
        """Print the timing line if any sample was dropped or late; return the exit code."""
        if self.timing.clean:
            return 0
        click.echo(self.timing.summary())
        return EXIT_TIMING

    def _stop(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None
        if self._status is not None:
            self._status.stop()
            self._status = None

    def phase(self, text: str) -> None:
        """Show a spinner with ``text`` until the next phase or sweep."""
        self._stop()
        self.doing = text
        options = _progress_options()
        if not options["disable"]:
            self._status = options["console"].status(text)
            self._status.start()

    def start(self, first: int, total: int) -> None:
        """Show a new bar: a sweep starts at step ``first`` of ``total``."""
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self._stop()
        self.doing = ""
        self.done, self.total = first, total
        self._progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} steps"),
            TimeRemainingColumn(),
            **_progress_options(),
        )
        self._progress.start()
        self._task = self._progress.add_task(self.name, total=total, completed=first)

    def step(self, step: Any, recording: Recording) -> None:
        """Count a step that is on disk, and its timing."""
        self.done = (self.done or 0) + 1
        self.timing.add(recording)
        self._progress.update(
            self._task, advance=1, description=f"{self.name}: {step.frequency_hz:7.3f} Hz"
        )

    def interrupted(self) -> str:
        """Return the line Ctrl-C prints: what was kept, and how to continue."""
        again = "run the same command with --resume to continue"
        if self.doing and not self.doing.startswith("starting"):
            return f"interrupted while {self.doing}: every sweep is kept in {self.out}; {again}"
        if self.done is None:
            what = "the run" if self.folder else "the sweep"
            return f"interrupted before {what} started its first step; {again}"
        archive = str(Path(self.out) / f"{self.name}.h5") if self.folder else self.out
        return (
            f"interrupted: {archive} keeps {self.done} of {self.total} steps "
            f"(the step under way was dropped); {again}"
        )


@cli.command("rig-emulator")
@click.option(
    "--specimen",
    default="elbow_mech",
    show_default=True,
    help="Specimen of the simulated rig (elbow_mech, table1, damped).",
)
@click.option("--seed", type=_SEED, default=0, show_default=True, help="0 to 2**63-1.")
@click.option(
    "--name",
    default="sysid_jms_rig",
    show_default=True,
    help="Rig name: the prefix of the LSL streams.",
)
@click.option("--once", is_flag=True, help="Exit after serving one sweep.")
def rig_emulator_command(specimen: str, seed: int, name: str, once: bool) -> None:
    """Serve the simulated elbow JMS over Lab Streaming Layer, in real time (Ctrl-C stops it)."""
    from .acquisition.emulator import serve_emulator
    from .acquisition.sim import SPECIMENS

    if specimen not in SPECIMENS:
        raise ParameterError(f"unknown specimen {specimen!r}; known: {', '.join(SPECIMENS)}")
    click.echo(f"rig emulator: streams {name}_measurements; waiting for {name}_command", err=True)
    try:
        serve_emulator(
            name=name,
            specimen=specimen,
            seed=seed,
            once=once,
            log=lambda msg: click.echo(msg, err=True),
        )
    except KeyboardInterrupt:  # how a server is stopped: not a failure
        click.echo("rig emulator: stopped", err=True)


@cli.command("info")
@click.argument("archive", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def info_command(archive: str, as_json: bool) -> None:
    """Say what an archive holds."""
    from ._files import open_regular

    # a missing or unreadable archive is told before h5py is imported: at once
    open_regular(archive, error=ArchiveError, what="archive").close()
    from .archive import read_info

    info = read_info(archive)
    if as_json:
        click.echo(json.dumps(info.to_dict(), indent=2))
        return
    console = _console()
    state = "complete" if info.complete else ("ABORTED" if info.abort_reason else "incomplete")
    if info.being_written:
        state += ", being written by another process right now"
    console.print(
        f"{archive}: {state}, protocol {info.protocol_name!r}, alpha {info.alpha:g}, "
        f"{info.sample_rate_hz:g} Hz, {len(info.steps)}/{info.n_steps_planned} steps, "
        f"rig {info.rig_kind}, schema v{info.schema_version}, created {info.created_utc}"
    )
    if info.abort_reason:
        kind = {"limit": "safety limit", "fault": "rig fault"}.get(info.abort_kind or "", "stop")
        console.print(f"abort ({kind}): {info.abort_reason}")
    rows = [
        (str(s.index), f"{s.frequency_hz:.4f}", f"{s.amplitude_mps:.4g}", str(s.n_samples))
        + (f"{s.dwell_s:.3f}", f"{s.dwell_planned_s:.3f}", s.dwell_stop)
        + (", ".join(s.flags),)
        for s in info.steps
    ]
    columns = (
        "step",
        "frequency [Hz]",
        "amplitude [m/s]",
        "samples",
        "dwell [s]",
        "planned [s]",
        "stop",
        "flags",
    )
    _show(console, columns, rows, left={"flags"})


@cli.command("estimate")
@click.argument("archive", type=click.Path(dir_okay=False))
@_out_option("FRF file to write: .csv or .h5 (refuses to overwrite).")
def estimate_command(archive: str, out: str) -> None:
    """Estimate the tension and position FRFs of an archive, with sigma and flags."""
    from .frf import estimate_archive, write_frf

    if os.path.lexists(out):  # fails fast; the write itself never overwrites either
        raise InputFileError(f"{out!r} already exists; refusing to overwrite it")
    with _busy(f"estimating the frequency responses of {archive}"):
        frfs = estimate_archive(archive)
        write_frf(frfs, out)
    for tension, position in zip(frfs[::2], frfs[1::2], strict=True):  # one pair per angle
        _print_frf_pair(out, tension, position)


def _print_frf_pair(out: str, tension: Any, position: Any) -> None:
    """Print one angle's (or the one operating point's) tension and position FRF table."""
    columns = (
        "f [Hz]",
        "|F_M/U_F| [N s/m]",
        "phase [deg]",
        "sigma",
        "SNR [dB]",
        "|X_EL/U_F| [s]",
        "SNR [dB]",
        "flags",
    )
    rows = [
        (
            f"{tension.frequency_hz[i]:.3f}",
            f"{tension.magnitude[i]:.5g}",
            f"{tension.phase_deg[i]:.2f}",
            f"{tension.sigma[i]:.2g}",
            f"{tension.snr_db[i]:.0f}",
            f"{position.magnitude[i]:.4g}",
            f"{position.snr_db[i]:.0f}",
            ", ".join(tension.flags[i]),
        )
        for i in range(len(tension))
    ]
    title = f"{out}: {len(tension)} points per output"
    if tension.angle_deg is not None:
        rho = "" if tension.rho is None else f", rho {tension.rho:.4g}, alpha {tension.alpha:.4g}"
        title = f"{out} at {tension.angle_deg:g} deg{rho}: {len(tension)} points per output"
    _show(_console(), columns, rows, title=title, left={"flags"})


@cli.command("import")
@click.argument("recording", type=click.Path(dir_okay=False))
@click.option(
    "--alpha", type=_ALPHA, required=True, help="Decoupling gain of the recording, 0 to 5."
)
@_out_option("Archive to create (HDF5); never overwritten.")
def import_command(recording: str, alpha: float, out: str) -> None:
    """Import a CSV or MAT recording made elsewhere as an archive."""
    from .archive import import_recording, read_info

    with _busy(f"importing {recording}"):
        import_recording(recording, alpha=alpha, out=out)
    info = read_info(out)
    freqs = [s.frequency_hz for s in info.steps]
    click.echo(
        f"{out}: imported {len(freqs)} steps, {min(freqs):.4g}-{max(freqs):.4g} Hz, "
        f"{info.sample_rate_hz:g} Hz sampling"
    )


@cli.command("fit")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option(
    "--fix",
    "fixes",
    multiple=True,
    metavar="NAME=VALUE",
    help="Fix a parameter at a value (SI); repeatable.",
)
@click.option(
    "--free",
    "frees",
    multiple=True,
    metavar="NAME",
    help="Let a parameter vary that is fixed by default (e.g. k_lc); repeatable.",
)
@click.option(
    "--start",
    "start_name",
    default="damped",
    show_default=True,
    help="Start values: a preset name, or a TOML/JSON params file.",
)
@_tolerance_option
@click.option(
    "--profile",
    is_flag=True,
    help="Profile-likelihood intervals for every free parameter (they are computed anyway "
    "where a Wald interval is not to be trusted).",
)
@click.option("--include-flagged", is_flag=True, help="Fit flagged FRF points too.")
@click.option(
    "--out",
    "out",
    default=None,
    type=click.Path(dir_okay=False),
    help="FIT.json to write (plain JSON; refuses to overwrite).",
)
@click.option(
    "--angle",
    "angle",
    type=_Finite(min=-360.0, max=360.0),
    default=None,
    metavar="DEG",
    help="Data measured across angles: fit this angle only, into --out.",
)
@click.option(
    "--out-dir",
    "out_dir",
    default=None,
    type=click.Path(file_okay=False),
    help="Data measured across angles: write FIT_<angle>deg.json per angle into this folder.",
)
def fit_command(
    inputs: tuple[str, ...],
    fixes: tuple[str, ...],
    frees: tuple[str, ...],
    tolerances: tuple[tuple[str, float], ...],
    start_name: str,
    profile: bool,
    include_flagged: bool,
    out: str | None,
    angle: float | None,
    out_dir: str | None,
) -> None:
    """Fit the AA model jointly to FRFs (CSV/HDF5 from estimate, or archives).

    Data measured across angles are fitted one angle at a time: give --angle
    DEG with --out, or --out-dir for one FIT_<angle>deg.json per angle.
    """
    if (out is None) == (out_dir is None):
        raise click.UsageError("give --out FIT.json, or --out-dir DIR for data across angles")
    if out is not None and os.path.lexists(out):  # fails fast; the write never overwrites
        raise InputFileError(f"{out!r} already exists; refusing to overwrite it")
    if out_dir is not None and os.path.lexists(out_dir) and not os.path.isdir(out_dir):
        raise InputFileError(f"{out_dir!r} exists and is not a folder")
    settings = _fit_settings(
        fixes,
        tolerances,
        frees,
        start=start_name,
        include_flagged=include_flagged,
        profile=profile,
    )
    settings.start_parameters()  # a bad --start fails before any work
    with _busy(f"fitting the model to {len(inputs)} input(s)"):
        _fit_and_write(inputs, settings, out=out, angle=angle, out_dir=out_dir)


def _fit_and_write(
    inputs: Sequence[str],
    settings: Any,
    *,
    out: str | None,
    angle: float | None,
    out_dir: str | None,
) -> None:
    """Fit (each angle separately, for data across angles), write and print the FIT file(s)."""
    from .batch.pipeline import check_fit_file_names, fit_by_angle, fit_file_name
    from .frf import load_frfs
    from .frf.archive import by_angle

    _distinct_inputs(inputs)
    frfs = [frf for path in inputs for frf in load_frfs(path)]
    measured = [a for a in by_angle(frfs) if a is not None]
    if out is not None and angle is None and len(measured) > 1:
        raise click.UsageError(
            f"the inputs were measured at {len(measured)} angles "
            f"({', '.join(f'{a:g}' for a in measured)} deg): fit one with --angle DEG, or "
            "each with --out-dir DIR"
        )
    if out_dir is not None and not measured:
        raise click.UsageError("--out-dir is for data measured across angles; give --out")
    angles = None if angle is None else [angle]
    targets: dict[float, Path] = {}
    if out_dir is not None:  # every name checked before the first fit is written
        check_fit_file_names(angles or measured)
        targets = {a: Path(out_dir) / fit_file_name(a) for a in angles or measured}
        taken = [str(p) for p in targets.values() if os.path.lexists(p)]
        if taken:
            raise InputFileError(f"{taken[0]!r} already exists; refusing to overwrite it")
    results = fit_by_angle(inputs, settings, frfs=frfs, angles=angles)
    if out is not None:
        (result,) = results.values()
        result.write_json(out)
        _print_fit(result, out)
        return
    folder = Path(out_dir)  # type: ignore[arg-type]
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputFileError(f"cannot create {str(folder)!r}: {exc.strerror or exc}") from None
    for a, result in results.items():
        result.write_json(targets[a])
        _print_fit(result, str(targets[a]))


def _distinct_inputs(inputs: Sequence[str]) -> None:
    """Refuse one file given twice: its data would count twice, halving every variance."""
    seen: dict[tuple[int, int], str] = {}
    for path in inputs:
        try:
            st = os.stat(path)
        except OSError:
            continue  # missing or unreadable: reading it says so
        first = seen.setdefault((st.st_dev, st.st_ino), path)
        if first != path or list(inputs).count(path) > 1:
            raise InputFileError(
                f"{path!r} is given twice{'' if first == path else f' (as {first!r})'}: its "
                "data would count twice; give each input once"
            )


@cli.command("run")
@click.argument("protocols", nargs=-1, required=True, type=click.Path(dir_okay=False))
@_out_option("Folder to create: archives, frf.csv, FIT.json and report.html.", folder=True)
@click.option("--rig", "rig_name", default=None, metavar="sim", help="Override the protocols' rig.")
@click.option(
    "--seed",
    type=_SEED,
    default=None,
    help="Seed of the simulated rig; protocol i uses seed + i, at most 2**63-1 "
    "(default 0; --resume uses the archives').",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue a killed run in its folder: keep complete archives, resume the rest.",
)
@click.option("--fix", "fixes", multiple=True, metavar="NAME=VALUE", help="As for fit.")
@click.option("--free", "frees", multiple=True, metavar="NAME", help="As for fit.")
@_tolerance_option
def run_command(
    protocols: tuple[str, ...],
    out: str,
    rig_name: str | None,
    seed: int | None,
    resume: bool,
    fixes: tuple[str, ...],
    frees: tuple[str, ...],
    tolerances: tuple[tuple[str, float], ...],
) -> int:
    """Sweep each protocol, estimate, fit jointly and report: the main job.

    Protocols across angles (angles_deg) are fitted per angle: FIT_<angle>deg.json
    each, frf.csv with the angle columns, and the report of the first angle.
    A protocol with a [design] table runs alone: a sequential design on the
    rig (docs/design.md) instead of its sweep.
    """
    with (
        _StepProgress("sweep", out, folder=True) as progress,
        _resume_hint(InputFileError, resume, "use --resume to continue a killed run in it"),
    ):
        progress.phase("starting: reading the protocols, preparing the rig")
        from .batch import identify

        def started(name: str, first: int, total: int) -> None:
            progress.name = name
            progress.start(first, total)

        outputs = identify(
            protocols,
            out,
            rig=rig_name,
            seed=seed,
            settings=_fit_settings(fixes, tolerances, frees),
            resume=resume,
            on_sweep=started,
            on_step=progress.step,
            on_phase=progress.phase,
        )
    click.echo(f"report: {outputs.report}")
    if len(outputs.fits) > 1:  # across angles: one FIT file per angle, the first shown
        click.echo(f"fits, one per angle: {', '.join(p.name for p in outputs.fits)}")
    _print_fit(outputs.result, str(outputs.fit))
    return progress.timing_code()


@cli.command("report")
@click.argument("sources", nargs=-1, required=True, type=click.Path())
@click.option(
    "--out",
    "out",
    required=True,
    type=_ReportPath(),
    help="Report to write: .html (self-contained) or .pdf; refuses to overwrite.",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["html", "pdf"]),
    default=None,
    help="Must agree with the suffix of --out (the default).",
)
@click.option("--db", is_flag=True, help="Draw magnitudes in dB rather than on a log axis.")
def report_command(sources: tuple[str, ...], out: str, fmt: str | None, db: bool) -> None:
    """Write a model-vs-experiment report from run folders or FIT.json files."""
    suffix = Path(out).suffix.lower().lstrip(".")
    if fmt is not None and fmt != suffix:
        raise ParameterError(f"--format {fmt} but --out {out!r} is .{suffix}; give one of them")
    with _busy(f"writing {out}: figures and tables"):
        from .report import write_report

        path = write_report(sources, out, fmt=fmt, db=db)
    click.echo(f"{path}: written")


@cli.command("refit")
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@_out_option("Folder for the result folders and summary.csv.", folder=True)
@click.option(
    "--workers",
    type=click.IntRange(min=1, max=256),
    default=None,
    help="Local worker processes, 1 to 256 (default: one per core).",
)
@click.option(
    "--scheduler",
    default=None,
    metavar="ADDRESS",
    help="Run on a Dask distributed cluster at this address instead.",
)
@click.option(
    "--connect-timeout",
    "connect_timeout",
    type=_Finite(min=0.1, max=3600.0),
    default=10.0,
    show_default=True,
    metavar="SECONDS",
    help="Dask: give up reaching the scheduler after this long.",
)
@click.option(
    "--worker-timeout",
    "worker_timeout",
    type=_Finite(min=0.1, max=86400.0),
    default=60.0,
    show_default=True,
    metavar="SECONDS",
    help="Dask: fail the unfinished archives once the cluster has had no worker this long.",
)
@click.option("--fix", "fixes", multiple=True, metavar="NAME=VALUE", help="As for fit.")
@click.option("--free", "frees", multiple=True, metavar="NAME", help="As for fit.")
@_tolerance_option
@click.option("--start", "start_name", default="damped", show_default=True, help="As for fit.")
@click.option("--force", is_flag=True, help="Re-fit archives whose result already matches.")
def refit_command(
    paths: tuple[str, ...],
    out: str,
    workers: int | None,
    scheduler: str | None,
    connect_timeout: float,
    worker_timeout: float,
    fixes: tuple[str, ...],
    frees: tuple[str, ...],
    tolerances: tuple[tuple[str, float], ...],
    start_name: str,
    force: bool,
) -> int:
    """Re-estimate and re-fit every archive in files or folders (exit 1 if any failed)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from .batch import find_archives, refit

    if workers is not None and scheduler is not None:
        raise ParameterError("give either --workers or --scheduler, not both")
    settings = _fit_settings(fixes, tolerances, frees, start=start_name)
    settings.start_parameters()
    total = len(find_archives(paths, exclude=Path(out)))
    with Progress(
        TextColumn("refit"), BarColumn(), MofNCompleteColumn(), **_progress_options()
    ) as progress:
        task = progress.add_task("refit", total=total)
        rows = refit(
            paths,
            out,
            settings=settings,
            workers=workers,
            scheduler=scheduler,
            force=force,
            on_done=lambda row: progress.advance(task),
            connect_timeout_s=connect_timeout,
            worker_timeout_s=worker_timeout,
        )
    counts = {k: sum(r.status == k for r in rows) for k in ("ok", "skipped", "failed")}
    busy = sum(r.status == "skipped" and bool(r.error) for r in rows)
    click.echo(
        f"{out}/summary.csv: {counts['ok']} fitted, {counts['skipped'] - busy} skipped "
        f"(already done), {busy} being written, {counts['failed']} failed"
    )
    for r in rows:
        if r.error:
            click.echo(f"{r.status}: {r.path}: {r.error}")
    return 1 if counts["failed"] else 0


def _fit_settings(
    fixes: Sequence[str],
    tolerances: Sequence[tuple[str, float]],
    frees: Sequence[str],
    **options: Any,
) -> Any:
    """Return the FitSettings of the --fix, --tolerance and --free options (and others)."""
    from .fit import FitSettings
    from .model import parse_assignment

    return FitSettings.from_cli(
        fixed=dict(parse_assignment(a) for a in fixes),
        tolerance=dict(tolerances),
        extra_free=frees,
        **options,
    )


def _show(
    console: Console,
    columns: Sequence[str],
    rows: Sequence[Sequence[str]],
    *,
    title: str | None = None,
    left: Collection[str] = (),
) -> None:
    """Print a table that fits the console, wrapped where it can be, else stacked.

    Headers and cells with spaces wrap. When rich would still have to cut a
    word (and mark it with an ellipsis), the columns are split over several
    tables that each repeat the first column, so no number is ever cut.
    ``left`` names the left-aligned columns.
    """
    from rich.table import Table
    from rich.text import Text

    def build(cols: Sequence[int], heading: str | None) -> Table:
        # Text, not markup: "[deg]" or "[m/s]" in a header is a unit, not a style
        table = Table(title=heading and Text(heading), title_justify="left")
        for i in cols:
            justify = "left" if columns[i] in left else "right"
            table.add_column(Text(columns[i]), justify=justify)
        for row in rows:
            table.add_row(*(Text(row[i]) for i in cols))
        return table

    def rendered(cols: Sequence[int], heading: str | None) -> str | None:
        """Render the table as the console would print it; None where rich would cut a word."""
        with console.capture() as captured:
            console.print(build(cols, heading))
        text = captured.get()
        return None if "\N{HORIZONTAL ELLIPSIS}" in text else text  # what rich cuts, it marks

    def fits(cols: Sequence[int]) -> bool:
        return rendered(cols, None) is not None

    whole = rendered(range(len(columns)), title)
    if whole is not None:  # printed as rendered: one layout, not two
        console.print(Text.from_ansi(whole), end="", soft_wrap=True)
        return
    groups = [[0]]
    for i in range(1, len(columns)):
        if len(groups[-1]) > 1 and not fits([*groups[-1], i]):
            groups.append([0])
        groups[-1].append(i)
    for k, cols in enumerate(groups):
        console.print(build(cols, title if k == 0 or title is None else f"{title} (continued)"))


def _print_fit(result: FitResult, out: str) -> None:
    console = _console()
    st = result.statistics
    title = (
        f"{out}: chi2 {st.chi2:.1f}, reduced chi2 {st.redchi:.3f} "
        f"({st.n_points} points, {st.n_free} free)"
    )
    columns = ("parameter", "unit", "start", "value", "stderr", "95 % interval", "determined")
    rows = []
    for name, p in result.parameters.items():
        if p.vary:
            lo, hi = p.ci95
            det = "yes" if p.determined else ("NO, at bound" if p.at_bound else "NO")
            kind = " (profile)" if p.interval == "profile" else ""
            rows.append(
                (
                    name,
                    p.unit,
                    f"{p.start:.5g}",
                    f"{p.value:.6g}",
                    _g(p.stderr, ".3g"),
                    f"[{_g(lo, '.5g')}, {_g(hi, '.5g')}]{kind}",
                    det,
                )
            )
        else:
            tol = p.tolerance_rel or 0.0
            note = f"fixed +-{100 * tol:.0f} %" if tol else "fixed"
            rows.append((name, p.unit, "", f"{p.value:.6g}", note, "", ""))
    _show(console, columns, rows, title=title, left={"parameter", "unit"})
    columns = ("dataset", "output", "alpha", "points", "excluded", "reduced chi2", "fit %")
    rows = [
        (d.dataset, d.output, f"{d.alpha:g}", str(d.n_points), str(d.n_excluded))
        + (f"{d.redchi:.3f}", _g(d.nrmse_fit_pct, ".3f"))
        for d in result.datasets
    ]
    _show(console, columns, rows, title="Datasets", left={"dataset", "output"})
    for line in result.identifiability.advice:
        console.print(f"[bold]note:[/bold] {line}", highlight=False)
    for combo in result.identifiability.combinations:
        console.print(f"[bold]note:[/bold] {combo.note}", highlight=False)
    verdict = result.verdict
    console.print(f"[bold]verdict: {verdict.status}[/bold]", highlight=False)
    for line in verdict.lines:
        console.print(f"  {line}", highlight=False, soft_wrap=True)
    for line in result.warnings:
        console.print(f"[bold]warning:[/bold] {line}", highlight=False, soft_wrap=True)


def _g(x: float | None, spec: str) -> str:
    """Return a number, or a dash where there is none (not determined)."""
    return "-" if x is None else format(x, spec)


def _print_analysis(analysis: PoleZeroAnalysis) -> None:
    from .model import PARAMETER_SPECS

    console = _console()
    rows = [
        (name, f"{value:.6g}", PARAMETER_SPECS[name].unit, PARAMETER_SPECS[name].description)
        for name, value in analysis.parameters.to_dict().items()
    ]
    _show(
        console,
        ("name", "value", "unit", "meaning"),
        rows,
        title="Parameters",
        left={"name", "unit", "meaning"},
    )

    labels = {
        "tension": "U_F -> F_M (9)",
        "applied": "U_F -> F_A (10)",
        "position": "U_F -> X_EL (11)",
    }
    rows = [
        ("all (Delta, eq. 8)", f"pole ({r.kind if r.kind == 'pair' else 'real'})")
        + (f"{r.frequency_hz:.4f}", f"{r.damping_ratio:.4g}")
        for r in analysis.poles
    ]
    for name, zs in analysis.zeros.items():
        rows += [
            (labels[name], f"zero ({r.kind if r.kind == 'pair' else 'real'})")
            + (f"{r.frequency_hz:.4f}", f"{r.damping_ratio:.4g}")
            for r in zs
        ] or [(labels[name], "no zeros", "", "")]
    _show(
        console,
        ("transfer function", "root", "frequency [Hz]", "damping ratio"),
        rows,
        title=f"Exact poles and zeros (alpha = {analysis.alpha:g})",
        left={"transfer function", "root"},
    )

    names = {
        "lfp": "low-frequency pole (14)",
        "lfz": "low-frequency zero (15)",
        "mrz": "mid-range zero (21)",
    }
    rows = [
        (names[e["name"]], e["of"], f"{e['approx_hz']:.4f}", f"{e['exact_hz']:.4f}")
        + (f"{e['error_hz']:+.4f}", f"{e['error_pct']:+.3f}")
        for e in analysis.approx_errors
    ]
    _show(
        console,
        ("approximation", "of", "approx [Hz]", "exact [Hz]", "error [Hz]", "error [%]"),
        rows,
        title="The paper's approximations",
        left={"approximation", "of"},
    )
    ia = analysis.ideal_alpha
    console.print(
        f"Ideal decoupling gain: exact {ia['exact']:.6f} (numerator of (11) zero at DC), "
        f"approx k_ant/k_ag {ia['approx']:.6f} (eq. 23), "
        f"error {100 * (ia['approx'] - ia['exact']) / ia['exact']:+.3f} %"
    )


@cli.command("schedule")
@click.argument("fits", nargs=-1, required=True, type=click.Path(dir_okay=False))
@_out_option("Schedule to write: .csv (the controller's table) or .json (refuses to overwrite).")
@click.option(
    "--step-deg",
    type=_Finite(min=0.01, max=90.0),
    default=1.0,
    show_default=True,
    help="Angle step of the CSV table [deg].",
)
def schedule_command(fits: tuple[str, ...], out: str, step_deg: float) -> None:
    """Build the gain schedule alpha*(theta) from one FIT file per angle (docs/schedule.md)."""
    from .fit.schedule_files import read_schedule_inputs, write_schedule

    if os.path.lexists(out):  # fails fast; the write never overwrites
        raise InputFileError(f"{out!r} already exists; refusing to overwrite it")
    inputs = read_schedule_inputs(fits)
    schedule = inputs.schedule()
    write_schedule(schedule, out, step_deg=step_deg)
    click.echo("angle_deg  alpha      95 % interval          rho      source")
    for p in schedule.points:
        lo, hi = p.interval95()
        click.echo(
            f"{p.angle_deg:9g}  {p.alpha:<9.5g}  [{lo:.5g}, {hi:.5g}]{'':<4}  {p.rho:<7.4g}  "
            f"{p.source}"
        )
    lo, hi = schedule.angle_range_deg
    click.echo(
        f"interpolant: degree {schedule.degree} in log alpha over {lo:g}-{hi:g} deg "
        "(not extrapolated)"
    )
    for line in (*inputs.skipped, *schedule.notes):
        click.echo(f"note: {line}")
    click.echo(f"wrote {out}")


def _one_line(text: str) -> str:
    """Return a message as one line, its control characters escaped as repr shows them.

    A file's name may hold a newline; the error must still be one line.
    """
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI in-process and return its exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; ``sys.argv[1:]`` when None. None
        at all shows the help (exit 0).

    Returns
    -------
    int
        0 on success; 1 when ``refit`` finished with failed archives; 2 on bad
        input, 3 when the rig stopped a sweep (one ``error:`` line on stderr
        for both); 4 when a live sweep completed with dropped or late samples
        (:data:`EXIT_TIMING`); 130 on Ctrl-C (:data:`EXIT_INTERRUPTED`: one
        ``interrupted:`` line says what was kept and how to continue).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        result = cli.main(args=args or ["--help"], prog_name="sysid-jms", standalone_mode=False)
    except RigError as exc:
        click.echo(f"error: {_one_line(str(exc))}", err=True)
        return 3
    except SysidError as exc:
        click.echo(f"error: {_one_line(str(exc))}", err=True)
        return 2
    except _Interrupted as exc:
        click.echo(_one_line(exc.format_message()), err=True)
        return EXIT_INTERRUPTED
    except click.ClickException as exc:
        click.echo(f"error: {_one_line(exc.format_message())}", err=True)
        return exc.exit_code
    except click.exceptions.Abort:  # Ctrl-C in a command that keeps nothing half-done
        click.echo("interrupted: nothing half-written is left; run the command again", err=True)
        return EXIT_INTERRUPTED
    return result if isinstance(result, int) else 0


@cli.command("design")
@click.argument("fit_json", type=click.Path(dir_okay=False))
@click.option(
    "--protocol",
    "protocol_file",
    required=True,
    type=click.Path(dir_okay=False),
    help="The protocol being run: its band, timing, amplitude schedule and limits.",
)
@click.option(
    "--target",
    type=click.Choice(["ideal_alpha", "lfp", "lfz", "mrz", "parameters"]),
    default="ideal_alpha",
    show_default=True,
    help="What to measure more precisely (parameters: all free ones, D-optimal).",
)
@click.option(
    "--alpha",
    "alphas",
    multiple=True,
    type=_Finite(min=0.0, max=5.0),
    help="An alpha the next step may use; repeatable (default: the protocol's).",
)
@click.option(
    "--target-alpha",
    type=_Finite(min=0.0, max=5.0),
    default=None,
    help="The alpha of lfz and mrz (default: the protocol's).",
)
@click.option(
    "--width",
    type=_Finite(min=0.0, min_open=True, max=1e6),
    default=None,
    help="The 95 % interval width wanted (the target's unit): a step is worth no more.",
)
@click.option(
    "--time-left",
    "time_left",
    type=_Finite(min=0.1, max=43200.0),
    default=None,
    metavar="SECONDS",
    help="Refuse steps longer than this (rig time, ramps and settling included).",
)
@click.option(
    "--allow-alpha-change",
    is_flag=True,
    help="Let the next step use an --alpha other than the protocol's (its limits still hold).",
)
@click.option(
    "--top", type=click.IntRange(min=1, max=1000), default=5, show_default=True, help="Rows."
)
def design_command(
    fit_json: str,
    protocol_file: str,
    target: str,
    alphas: tuple[float, ...],
    target_alpha: float | None,
    width: float | None,
    time_left: float | None,
    allow_alpha_change: bool,
    top: int,
) -> None:
    """Propose the next step that shrinks a target's uncertainty fastest (see docs/design.md).

    The noise of the fit's points is taken as played with the protocol's
    amplitude schedule through its nominal model.
    """
    from .exceptions import ProtocolError
    from .excitation import load_protocol
    from .fit import FitResult
    from .fit.design import CandidateSet, NoiseModel, Prior, design_next_step, target_width
    from .fit.solve import Z95

    protocol = load_protocol(protocol_file)
    if protocol.angles_deg is not None:  # as a [design] table: one operating point
        raise ProtocolError(
            f"{protocol_file}: a design proposes a step at one operating point, and this "
            f"protocol is across {len(protocol.angles_deg)} angle(s) (angles_deg); give a "
            "protocol of one operating point"
        )
    other = [a for a in alphas if a != protocol.alpha]
    if other and not allow_alpha_change:
        raise click.UsageError(
            f"--alpha {other[0]:g} is not the protocol's alpha ({protocol.alpha:g}, "
            f"{protocol.mode} control): add --allow-alpha-change to let the next step change it"
        )
    result = FitResult.read_json(fit_json)
    cands = CandidateSet.for_protocol(protocol, alpha=alphas or None)
    at = protocol.alpha if target_alpha is None else target_alpha
    with _busy(f"scoring {len(cands)} candidate steps"):
        d = design_next_step(
            Prior.from_fit(result),
            NoiseModel.from_fit(result, protocol),
            protocol,
            cands,
            target=target,  # type: ignore[arg-type]
            target_alpha=at,
            width=width if target != "parameters" else None,
            max_step_s=time_left,
        )
    now = target_width(result, target, at)
    shown = "not determined" if now is None else f"{now:.4g}"
    value = "" if d.value is None else f" = {d.value:.6g}"
    what = (
        "largest relative 95 % interval width" if target == "parameters" else "95 % interval width"
    )
    click.echo(f"{target}{value}; its {what} in the fit: {shown}")
    if target != "parameters" and math.isfinite(d.criterion_now):
        lin = 2 * Z95 * math.sqrt(d.criterion_now)
        click.echo(f"linearised from the fit's points (as the expected widths below): {lin:.4g}")
    if width is not None and now is not None and now <= width:
        click.echo(f"the requested width {width:.4g} is reached: no further step is needed")
    click.echo("frequency_hz  alpha  dwell_s  step_s  expected_width  rate_per_s")
    for s in d.ranking[:top]:
        c = s.candidate
        assert c is not None
        exp = 2 * Z95 * math.sqrt(s.criterion) if target != "parameters" else math.nan
        click.echo(
            f"{c.frequency_hz:12.4f}  {c.alpha:5.3g}  {c.dwell_s:7.3f}  {c.step_s:6.2f}  "
            f"{exp:14.4g}  {s.rate:10.4g}"
        )
    if d.best_refused is not None:
        click.echo(f"refused, though it ranked higher: {d.best_refused.refused}")
    if d.proposal is None:
        kinds = {s.kind for s in d.refused}
        where = {
            "limit": "see the protocol's [limits]",
            "band": "the candidates are outside the protocol's band",
            "budget": "none fits in --time-left",
        }
        why = "; ".join(where[k] for k in ("limit", "band", "budget") if k in kinds)
        raise ProtocolError(f"every candidate step was refused: {why}")
    if not d.informative:
        raise ProtocolError(
            f"no allowed step (alpha {', '.join(f'{a:g}' for a in cands.alpha)}, "
            f"{protocol.frequencies.start_hz:g}-{protocol.frequencies.stop_hz:g} Hz) is expected "
            f"to determine {target} better"
        )


def console_main() -> None:
    """Entry point of the ``sysid-jms`` console script."""
    sys.exit(main())
