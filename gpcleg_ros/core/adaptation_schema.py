"""The schema of a model update (``/<joint>/model_update``, issue 11's adaptation): field
names and the layout label that names them. Its own module, with no import beyond the standard
library, so that the offline bag tools (bagio) and conversions read it without loading the
controllers' core."""

from __future__ import annotations

#: The values of a model update, in message order (std_msgs/Float64MultiArray ``data``).
MODEL_UPDATE_FIELDS: tuple[str, ...] = (
    ("window_start_s", "window_end_s", "a_kgm2", "b_Nms", "c_Nm", "a_std", "b_std", "c_std")
    + tuple(f"phi{i + 1}" for i in range(9)) + tuple(f"phi{i + 1}_std" for i in range(9))
    + ("residual_rms_Nm", "condition_number"))


def model_update_label(joint: str) -> str:
    """The layout label that names a model update's schema and joint (checked on reading)."""
    return f"gpcleg_ros model_update v1 {joint}: " + ",".join(MODEL_UPDATE_FIELDS)
