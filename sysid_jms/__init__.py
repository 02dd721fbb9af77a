"""sysid_jms: system identification of tendon-driven joint motion simulators.

The package follows the data flow ``model -> excitation -> acquisition ->
archive -> frf -> fit -> report``, with ``batch`` and ``cli`` on top. Only the
stable public names are re-exported here, and each is imported on first use
(``import sysid_jms`` alone loads neither numpy nor the model), so that the
command line answers at once.
"""

from __future__ import annotations

from ._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        "._version": ("__version__",),
        ".exceptions": ("InputFileError", "ParameterError", "SysidError"),
        ".model": (
            "OUTPUTS",
            "PARAMETER_NAMES",
            "PRESETS",
            "ModelResponse",
            "Parameters",
            "PoleZeroAnalysis",
            "Root",
            "analyse",
            "frequency_response",
            "ideal_alpha",
            "load_parameters",
            "poles",
            "preset",
            "state_space",
            "transfer_function",
            "zeros",
        ),
    },
)
