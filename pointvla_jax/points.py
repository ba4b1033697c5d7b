"""The public import path of point-cloud preprocessing; it lives in `pointvla_jax.core.points`."""

from pointvla_jax.core.points import (
    SAMPLING_METHODS,
    PointCloudError,
    check_point_cloud,
    crop_to_box,
    depth_to_points,
    farthest_point_indices,
    farthest_point_indices_from,
    preprocess_point_cloud,
    sample_points,
)

__all__ = ["SAMPLING_METHODS", "PointCloudError", "check_point_cloud", "crop_to_box", "depth_to_points",
           "farthest_point_indices", "farthest_point_indices_from", "preprocess_point_cloud", "sample_points"]
