"""The agonist/antagonist (AA) model: parameters, frequency responses, state space, poles/zeros.

This is the first stage of the data flow; it imports nothing else of sysid_jms
but the exceptions. Its names are imported on first use (numpy with them).
"""

from __future__ import annotations

from .._lazy import lazy_exports

__getattr__, __dir__, __all__ = lazy_exports(
    __name__,
    {
        ".elbow": (
            "ElbowGeometry",
            "MomentArm",
            "OperatingPoint",
            "check_range",
            "draw_geometry",
            "hold_positions",
            "ideal_alpha_physical",
            "linearise",
            "operating_point",
            "reference_geometry",
        ),
        ".elbow_check": (
            "Motion",
            "MotionDisturbance",
            "best_fixed_alpha",
            "ideal_schedule",
            "motion_disturbance",
            "motion_disturbances",
        ),
        ".elbow_sim": (
            "Commands",
            "QuasiStatic",
            "equilibrium_state",
            "simulate",
            "simulate_batch",
        ),
        ".parameters": (
            "PARAMETER_NAMES",
            "PARAMETER_SPECS",
            "PRESETS",
            "ParameterSpec",
            "Parameters",
            "load_parameters",
            "parse_assignment",
            "preset",
        ),
        ".polezero": (
            "PoleZeroAnalysis",
            "Root",
            "analyse",
            "approximations",
            "ideal_alpha",
            "poles",
            "zeros",
        ),
        ".response": ("OUTPUTS", "ModelResponse", "Output", "frequency_response", "transfer_parts"),
        ".statespace": (
            "PHYSICAL_OUTPUTS",
            "STATE_NAMES",
            "balance",
            "physical_matrices",
            "state_space",
            "transfer_function",
        ),
    },
)
