"""Camera-pose encodings (registry ``panoptes.catalogue.pose_encodings``): view-linear, view-fourier, none."""

from panoptes.pose.encodings import build_pose_encoding

__all__ = ["build_pose_encoding"]
