"""One identification job: inputs (archives or FRF files) -> FRFs -> fit -> FIT.json content."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path

from ..exceptions import FitError
from ..fit import FitResult, FitSettings, fit
from ..frf import FrequencyResponse, describe_input, load_frfs

__all__ = ["fit_inputs"]


def fit_inputs(
    paths: Sequence[str | Path],
    settings: FitSettings,
    *,
    frfs: Sequence[FrequencyResponse] | None = None,
) -> FitResult:
    """Estimate (when needed) and fit the inputs jointly; record the provenance.

    Parameters
    ----------
    paths : sequence of path
        Archives, or FRF files from ``sysid-jms estimate``.
    settings : FitSettings
    frfs : sequence of FrequencyResponse, optional
        The inputs' FRFs, when already estimated.

    Returns
    -------
    FitResult
        With ``provenance``: software version, time, settings (and their key),
        and each input's SHA-256 (and protocol, for archives).
    """
    from .. import __version__

    if frfs is None:
        frfs = [frf for path in paths for frf in load_frfs(path)]
    angles = sorted({f.angle_deg for f in frfs if f.angle_deg is not None})
    if len(angles) > 1:
        raise FitError(
            f"the inputs hold data at {len(angles)} angles ({', '.join(f'{a:g}' for a in angles)} "
            "deg); each angle is fitted on its own"
        )
    result = fit(frfs, **settings.fit_options())
    provenance = {
        "software_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "settings": settings.to_dict(),
        "settings_key": settings.key(),
        "inputs": [describe_input(p) for p in paths],
    }
    return dataclasses.replace(result, provenance=provenance)
