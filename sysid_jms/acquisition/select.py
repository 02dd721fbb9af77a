"""Choosing a rig from a protocol's ``[rig]`` table or a ``--rig`` option."""

from __future__ import annotations

from ..exceptions import ParameterError, RigError
from ..excitation import RigSpec
from .base import Rig
from .sim import DEFAULT_SPECIMEN, SimulatedRig

__all__ = ["open_rig"]


def open_rig(
    spec: RigSpec, *, override: str | None = None, seed: int = 0, speed: float | None = None
) -> Rig:
    """Open the rig a protocol asks for, or the one named by ``override``.

    Parameters
    ----------
    spec : RigSpec
        The protocol's rig table.
    override : str, optional
        ``"sim"``, ``"sim-elbow"`` or ``"lsl[:NAME]"``, as given to ``--rig``.
        ``sim-elbow`` takes the protocol's geometry when the protocol names
        that rig, else the reference geometry.
    seed : int, optional
        Seed of the simulated rig.
    speed : float, optional
        Simulated rig only: play at most this many times real time.

    Returns
    -------
    Rig

    Raises
    ------
    ParameterError
        If the rig kind is unknown.
    RigError
        If the rig cannot be used (e.g. --speed on a real rig).
    MissingExtraError
        If the LSL rig is asked for without pylsl.
    """
    kind = spec.kind
    if override is not None:
        kind, colon, name = override.partition(":")
        if colon and kind != "lsl":
            raise ParameterError(
                f"unknown rig {override!r}: only lsl takes a name (lsl:NAME); known: sim, "
                "sim-elbow, lsl[:NAME]"
            )
        if colon and not name:
            raise ParameterError(f"rig {override!r}: the LSL rig's name after 'lsl:' is empty")
    if kind == "sim":
        return SimulatedRig(specimen=spec.specimen or DEFAULT_SPECIMEN, seed=seed, speed=speed)
    if kind == "sim-elbow":
        return _sim_elbow(spec, seed=seed, speed=speed)
    if speed is not None:
        raise RigError("--speed applies to the simulated rig only")
    if kind == "lsl":
        from .lsl import DEFAULT_RIG_NAME, LslRig

        name = override.split(":", 1)[1] if override and ":" in override else None
        return LslRig(name or spec.name or DEFAULT_RIG_NAME)
    raise ParameterError(f"unknown rig {override!r}; known: sim, sim-elbow, lsl[:NAME]")


def _sim_elbow(spec: RigSpec, *, seed: int, speed: float | None) -> Rig:
    """Open the simulated nonlinear elbow (imported here: it needs scipy).

    Its geometry is the reference one unless the protocol's ``[rig]`` draws a
    hidden one (``geometry_seed``: ``draw_geometry(np.random.default_rng(seed))``).
    """
    import numpy as np

    from ..model.elbow import draw_geometry
    from .sim_elbow import SimElbowRig

    geometry = None
    if spec.kind == "sim-elbow" and spec.geometry_seed is not None:
        geometry = draw_geometry(np.random.default_rng(spec.geometry_seed))
    return SimElbowRig(geometry=geometry, seed=seed, speed=speed)
