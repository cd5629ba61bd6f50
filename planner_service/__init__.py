"""planner_service: the inference service for SV-WAM, a surround-view world-action driving planner."""

__version__ = "0.1.0"
