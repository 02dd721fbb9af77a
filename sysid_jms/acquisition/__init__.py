"""Acquisition: the Rig interface, the simulated elbow JMS, and rig selection.

Third stage of the data flow; it uses the model and the excitation. Its names
are imported on first use (scipy with the streaming specimen).
"""

from __future__ import annotations

from .._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        ".base": ("CHANNEL_UNITS", "CHANNELS", "DwellCallback", "Recording", "Rig"),
        ".safety": ("SampleGuard", "Stop", "StreamTolerance", "stop_ramp"),
        ".select": ("open_rig",),
        ".sim": ("SPECIMENS", "SensorModel", "SimulatedRig"),
        ".sim_elbow": ("AngleHold", "ExcursionSensors", "SimElbowRig"),
        ".streaming": ("StreamingSpecimen",),
        ".timing": ("TimingTally",),
    },
)
