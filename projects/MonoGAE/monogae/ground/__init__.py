"""monogae.ground: ground-plane geometry and the ground representations.

See ``plane`` (conventions, pose, ray casting, fitting), ``camera`` (projection-matrix
helpers), ``ground_map`` (depth / equation / refined maps), ``boxes`` (boxes standing on
the ground, the ground frame), ``camera_prior`` (a fixed camera's ground from its
training annotations) and ``io`` (denorm files).
"""
from .boxes import (camera_to_ground_boxes, camera_to_ground_points,
                    camera_to_ground_transform, ground_aligned_corners, ground_box_axes,
                    ground_frame, ground_to_camera_boxes, ground_to_camera_points,
                    ground_yaw_to_ry, ry_to_ground_yaw)
from .camera import (apply_homography, as_cam2img, camera_center, flip_cam2img, shift_cam2img,
                     pad_cam2img, pixel_rays, project_points, rotation_homography,
                     scale_cam2img, to_opencv_pixels)
from .camera_prior import (camera_ground_map, camera_ground_points, camera_key,
                           load_camera_ground_points, save_camera_ground_points)
from .ground_map import (ACCEPTED, REJECT_CAMERA_BELOW, REJECT_COLLINEAR,
                         REJECT_NORMAL_ANGLE, equation_map, grid_centers, grid_shape,
                         ground_depth_map, ground_triangles, rasterize_triangles,
                         refined_ground_map)
from .io import format_denorm, load_denorm, save_denorm
from .synthetic import make_scene
from .plane import (backproject_to_plane, fit_plane, level_to_camera_rotation,
                    normalize_plane, orient_like, plane_from_points, plane_to_pose,
                    point_plane_height, pose_to_plane, transform_plane)

__all__ = [
    'camera_to_ground_boxes', 'camera_to_ground_points', 'camera_to_ground_transform',
    'ground_aligned_corners', 'ground_box_axes', 'ground_frame', 'ground_to_camera_boxes',
    'ground_to_camera_points', 'ground_yaw_to_ry', 'ry_to_ground_yaw',
    'apply_homography', 'as_cam2img', 'camera_center', 'flip_cam2img', 'shift_cam2img',
    'pad_cam2img',
    'pixel_rays', 'project_points', 'rotation_homography', 'scale_cam2img',
    'to_opencv_pixels', 'camera_ground_map', 'camera_ground_points', 'camera_key',
    'load_camera_ground_points', 'save_camera_ground_points', 'ACCEPTED', 'REJECT_CAMERA_BELOW', 'REJECT_COLLINEAR',
    'REJECT_NORMAL_ANGLE', 'equation_map', 'grid_centers', 'grid_shape',
    'ground_depth_map', 'ground_triangles', 'rasterize_triangles', 'refined_ground_map',
    'format_denorm', 'load_denorm', 'save_denorm', 'backproject_to_plane', 'fit_plane',
    'level_to_camera_rotation', 'normalize_plane', 'orient_like', 'plane_from_points',
    'plane_to_pose', 'point_plane_height', 'pose_to_plane', 'transform_plane', 'make_scene'
]
