"""A designed experiment's log in its archive: its settings, why each step was chosen, its stop.

A sequential design (``sysid_jms.batch.design_loop``) archives each step it
plays as a normal step (``/steps/NNNN``, with the step's own ``alpha``), and
its log as plain attributes, written through
:meth:`~sysid_jms.archive.ArchiveWriter.write_log`::

    /design               attrs: the settings (target, target_alpha, width, budget_s,
                          max_steps, coarse, coarse_dwell_s, candidates: JSON text),
                          and once it stopped: stop_reason, stop_message, stop_width,
                          stop_elapsed_s
    /design/log/NNNN      attrs of step NNNN: phase, why (chosen before it is played),
                          rate, expected_width; then, once refitted: value, width,
                          low, high (the target's 95 % interval), elapsed_s, step_s

A number absent is not known (an undetermined target has no interval). This
module reads it back (:func:`read_design`).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py

from .._hdf5_typed import Typed
from ..exceptions import ArchiveError
from .reader import ArchiveInfo, _consistent, _label

__all__ = ["DesignRecord", "read_design"]

_STEP = re.compile(r"[0-9]{4,}")


@dataclass(frozen=True)
class DesignRecord:
    """What a design archive says of its experiment.

    Attributes
    ----------
    info : ArchiveInfo
        The archive's summary (its steps).
    settings : dict
        The ``/design`` attributes (the settings and, once stopped, the stop).
    log : dict
        Step index -> its ``/design/log/NNNN`` attributes.
    """

    info: ArchiveInfo
    settings: dict[str, Any] = field(default_factory=dict)
    log: dict[int, dict[str, Any]] = field(default_factory=dict)

    @property
    def is_design(self) -> bool:
        """Whether the archive holds a designed experiment's log."""
        return bool(self.settings)


def _plain(value: Any) -> Any:
    """Return an attribute as a plain Python number or string."""
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if hasattr(value, "item"):
        return value.item()
    return value


def _attrs(node: h5py.Group, where: str) -> dict[str, Any]:
    out = {}
    for key, value in node.attrs.items():
        value = _plain(value)
        if not isinstance(value, (bool, int, float, str)):
            raise ArchiveError(f"{where}: attribute {key!r} is not a number or a string")
        out[key] = value
    return out


def read_design(path: str | Path) -> DesignRecord:
    """Read an archive's design log (empty settings for an archive of a fixed sweep).

    Raises
    ------
    ArchiveError
        As :func:`~sysid_jms.archive.read_info`, or if ``/design`` is not a
        group of plain attributes.
    """
    label = _label(path)
    with _consistent(path) as (f, contents):
        if "design" not in f:
            return DesignRecord(contents.info)
        root = Typed(f, label, ArchiveError)
        design = root.member("design", h5py.Group, "a group")
        settings = _attrs(design, f"{label}: /design")
        log: dict[int, dict[str, Any]] = {}
        if "log" in design:
            group = Typed(
                Typed(design, f"{label}: /design", ArchiveError).member(
                    "log", h5py.Group, "a group"
                ),
                f"{label}: /design/log",
                ArchiveError,
            )
            for name in group.obj:
                if not _STEP.fullmatch(name):
                    raise group.fail(f"{name!r} is not a step's log (named 0000, 0001, ...)")
                node = group.member(name, h5py.Group, "a step's log")
                log[int(name)] = _attrs(node, f"{label}: /design/log/{name}")
    return DesignRecord(contents.info, settings, log)
