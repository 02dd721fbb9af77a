"""The ``sysid-jms`` command line: it parses, calls the library, and prints.

Every :class:`~sysid_jms.exceptions.SysidError` and every usage error becomes
one line ``error: <message>`` on stderr and exit code 2; nothing else is
caught, so a real bug still shows its traceback.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

import click
from rich.console import Console
from rich.table import Table

from . import __version__
from .exceptions import ParameterError, SysidError
from .model import (
    PARAMETER_SPECS,
    PoleZeroAnalysis,
    analyse,
    load_parameters,
    parse_assignment,
    preset,
)

__all__ = ["cli", "console_main", "main"]


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="sysid-jms")
def cli() -> None:
    """Identify the dynamics of tendon-driven joint motion simulators."""


@cli.command("model")
@click.option(
    "--alpha",
    type=float,
    default=0.0,
    show_default=True,
    help="Decoupling gain (x_AG = alpha x_ANT); 0 is dedicated control.",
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


def _print_analysis(analysis: PoleZeroAnalysis) -> None:
    console = Console()
    params = Table(title="Parameters", title_justify="left")
    for col in ("name", "value", "unit", "meaning"):
        params.add_column(col, justify="right" if col == "value" else "left")
    for name, value in analysis.parameters.to_dict().items():
        spec = PARAMETER_SPECS[name]
        params.add_row(name, f"{value:.6g}", spec.unit, spec.description)
    console.print(params)

    roots = Table(title=f"Exact poles and zeros (alpha = {analysis.alpha:g})", title_justify="left")
    for col in ("transfer function", "root", "frequency [Hz]", "damping ratio"):
        roots.add_column(col, justify="left" if col in ("transfer function", "root") else "right")
    rows = [("all (Delta, eq. 8)", "pole", r) for r in analysis.poles]
    labels = {
        "tension": "U_F -> F_M (9)",
        "applied": "U_F -> F_A (10)",
        "position": "U_F -> X_EL (11)",
    }
    for name, zs in analysis.zeros.items():
        rows += [(labels[name], "zero", r) for r in zs]
        if not zs:
            roots.add_row(labels[name], "no zeros", "", "")
    for label, what, r in rows:
        kind = "pair" if r.kind == "pair" else "real"
        roots.add_row(label, f"{what} ({kind})", f"{r.frequency_hz:.4f}", f"{r.damping_ratio:.4g}")
    console.print(roots)

    approx = Table(title="The paper's approximations", title_justify="left")
    for col in ("approximation", "of", "approx [Hz]", "exact [Hz]", "error [Hz]", "error [%]"):
        approx.add_column(col, justify="left" if col in ("approximation", "of") else "right")
    names = {
        "lfp": "low-frequency pole (14)",
        "lfz": "low-frequency zero (15)",
        "mrz": "mid-range zero (21)",
    }
    for e in analysis.approx_errors:
        approx.add_row(
            names[e["name"]],
            e["of"],
            f"{e['approx_hz']:.4f}",
            f"{e['exact_hz']:.4f}",
            f"{e['error_hz']:+.4f}",
            f"{e['error_pct']:+.3f}",
        )
    console.print(approx)
    ia = analysis.ideal_alpha
    console.print(
        f"Ideal decoupling gain: exact {ia['exact']:.6f} (numerator of (11) zero at DC), "
        f"approx k_ant/k_ag {ia['approx']:.6f} (eq. 23), "
        f"error {100 * (ia['approx'] - ia['exact']) / ia['exact']:+.3f} %"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI in-process and return its exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name; ``sys.argv[1:]`` when None.

    Returns
    -------
    int
        0 on success, 2 on bad input (one ``error:`` line on stderr).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        result = cli.main(args=args, prog_name="sysid-jms", standalone_mode=False)
    except SysidError as exc:
        click.echo(f"error: {exc}", err=True)
        return 2
    except click.ClickException as exc:
        click.echo(f"error: {exc.format_message()}", err=True)
        return exc.exit_code
    except click.exceptions.Abort:
        click.echo("error: aborted", err=True)
        return 130
    return result if isinstance(result, int) else 0


def console_main() -> None:
    """Entry point of the ``sysid-jms`` console script."""
    sys.exit(main())
