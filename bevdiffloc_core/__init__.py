"""bevdiffloc core: numpy/torch/rosbags only (never rclpy).

``bevdiffloc_core.Estimator`` and ``bevdiffloc_core.PoseEstimate`` are loaded lazily, so importing the
package stays light (no torch import until they are used).
"""

__all__ = ["Estimator", "PoseEstimate"]


def __getattr__(name: str):
    if name in ("Estimator", "PoseEstimate"):
        from bevdiffloc_core import estimator

        return getattr(estimator, name)
    raise AttributeError(f"module 'bevdiffloc_core' has no attribute {name!r}")
