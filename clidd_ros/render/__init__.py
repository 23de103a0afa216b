"""Exact ray-plane renderer used to make the ground-truth fixture bags.

``render(scene, camera, pose)`` intersects each pixel's ray with textured rectangles and looks
the texture up bilinearly; ``scenes`` builds the planar-flight and textured-room scenes and
their trajectories. numpy and OpenCV only, no ROS.
"""
from .geometry import (
    Camera,
    Pose,
    apply_homography,
    homography_between,
    look_at,
    plane_to_image_homography,
    quaternion_to_rotation,
    rotation_about,
    rotation_to_quaternion,
)
from .scene import Scene, TexturedPlane, bilinear, pixel_rays, render, to_uint8
from .textures import procedural_texture, value_noise

__all__ = [
    "Camera", "Pose", "Scene", "TexturedPlane", "apply_homography", "bilinear",
    "homography_between", "look_at", "pixel_rays", "plane_to_image_homography",
    "procedural_texture", "quaternion_to_rotation", "render", "rotation_about",
    "rotation_to_quaternion", "to_uint8", "value_noise",
]
