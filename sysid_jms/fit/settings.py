"""FitSettings: every choice that shapes a fit, as one frozen, hashable record.

The same record drives ``sysid-jms fit``, ``run`` and ``refit``; its hash tells
``refit`` whether an existing result was made with the same settings.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..exceptions import FitError
from ..model import PARAMETER_NAMES, PRESETS, Parameters, load_parameters, preset
from .residuals import DEFAULT_FREE

__all__ = ["FitSettings"]


@dataclass(frozen=True)
class FitSettings:
    """What to fit and how.

    Attributes
    ----------
    free : tuple of str
        Parameters that vary (fixed ones removed).
    fixed : tuple of (str, float)
        Parameters fixed at values.
    tolerance : tuple of (str, float)
        Relative standard uncertainty of fixed parameters (0.3 for 30 %);
        unnamed ones keep :data:`~sysid_jms.fit.DEFAULT_TOLERANCE`.
    start : str
        A preset name, or a TOML/JSON parameter file.
    include_flagged : bool
        Fit flagged points too.
    profile : bool
        Also compute profile-likelihood intervals.
    """

    free: tuple[str, ...] = DEFAULT_FREE
    fixed: tuple[tuple[str, float], ...] = field(default_factory=tuple)
    tolerance: tuple[tuple[str, float], ...] = field(default_factory=tuple)
    start: str = "damped"
    include_flagged: bool = False
    profile: bool = False

    def __post_init__(self) -> None:
        names = set(self.free) | {k for k, _ in self.fixed} | {k for k, _ in self.tolerance}
        unknown = sorted(names - set(PARAMETER_NAMES))
        if unknown:
            raise FitError(f"unknown parameter {unknown[0]!r}; known: {', '.join(PARAMETER_NAMES)}")
        fixed = tuple(sorted((str(k), float(v)) for k, v in self.fixed))
        object.__setattr__(self, "fixed", fixed)
        tolerance = tuple(sorted((str(k), float(v)) for k, v in self.tolerance))
        for name, t in tolerance:
            if not (math.isfinite(t) and 0.0 <= t <= 10.0):
                raise FitError(f"--tolerance {name}: expected 0-1000 %, got {100 * t:g} %")
        object.__setattr__(self, "tolerance", tolerance)
        keep = {k for k, _ in fixed}
        object.__setattr__(
            self, "free", tuple(n for n in PARAMETER_NAMES if n in set(self.free) and n not in keep)
        )

    @classmethod
    def from_cli(
        cls,
        *,
        fixed: Mapping[str, float],
        tolerance: Mapping[str, float] | None = None,
        extra_free: Sequence[str] = (),
        start: str = "damped",
        include_flagged: bool = False,
        profile: bool = False,
    ) -> FitSettings:
        """Build settings as the CLI states them: the defaults, plus --free, less --fix."""
        return cls(
            free=tuple(DEFAULT_FREE) + tuple(extra_free),
            fixed=tuple(fixed.items()),
            tolerance=tuple((tolerance or {}).items()),
            start=start,
            include_flagged=include_flagged,
            profile=profile,
        )

    def start_parameters(self) -> Parameters:
        """Return the start values (a preset, or read from the file)."""
        return preset(self.start) if self.start in PRESETS else load_parameters(self.start)

    def fit_options(self) -> dict[str, Any]:
        """Return the keyword arguments of :func:`~sysid_jms.fit.fit` these settings give."""
        return {
            "start": self.start_parameters(),
            "free": self.free,
            "fixed": dict(self.fixed),
            "tolerance": dict(self.tolerance),
            "include_flagged": self.include_flagged,
            "profile": self.profile,
        }

    def to_dict(self) -> dict[str, Any]:
        """Return a plain-JSON dict (``tolerance`` only when one is stated)."""
        out: dict[str, Any] = {
            "free": list(self.free),
            "fixed": dict(self.fixed),
            "start": self.start,
            "include_flagged": self.include_flagged,
            "profile": self.profile,
        }
        if self.tolerance:
            out["tolerance"] = dict(self.tolerance)
        return out

    def key(self) -> str:
        """Return a short hash of the settings (and of the start file's content, if any)."""
        content = self.to_dict()
        if self.start not in PRESETS:
            content["start_values"] = self.start_parameters().to_dict()
        text = json.dumps(content, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]
