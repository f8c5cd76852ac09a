"""Geometry in the PASCAL3D+ convention: rotations, the camera, projection, pose error."""

from .camera import PASCAL3D_FOCAL, PASCAL3D_VIEWPORT, PascalCamera, camera_position, project_points
from .rotations import pose_to_rotation, rot_x, rot_z, rotation_error, rotation_to_pose, wrap_angle

__all__ = [
    "PascalCamera",
    "PASCAL3D_FOCAL",
    "PASCAL3D_VIEWPORT",
    "camera_position",
    "project_points",
    "pose_to_rotation",
    "rotation_to_pose",
    "rotation_error",
    "rot_x",
    "rot_z",
    "wrap_angle",
]
