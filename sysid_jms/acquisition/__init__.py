"""Acquisition: the Rig interface, the simulated elbow JMS, and rig selection.

Third stage of the data flow; it uses the model and the excitation.
"""

from __future__ import annotations

from .base import CHANNEL_UNITS, CHANNELS, Recording, Rig
from .safety import SampleGuard, Stop, StreamTolerance, stop_ramp
from .select import open_rig
from .sim import SPECIMENS, SensorModel, SimulatedRig
from .streaming import StreamingSpecimen

__all__ = [
    "CHANNELS",
    "CHANNEL_UNITS",
    "SPECIMENS",
    "Recording",
    "Rig",
    "SampleGuard",
    "SensorModel",
    "SimulatedRig",
    "Stop",
    "StreamTolerance",
    "StreamingSpecimen",
    "open_rig",
    "stop_ramp",
]
