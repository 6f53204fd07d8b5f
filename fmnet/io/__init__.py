"""fmnet.io: reading the user's images and cameras, writing depth, flow, poses, point clouds and pictures.

Formats and conventions are described in each module and in docs/api.md; ``write_prediction`` writes everything
``fmd infer`` produces for one source.
"""

from fmnet.extras import require_extra

require_extra("cli", "fmnet.io")

from fmnet.io.depth import (depth_png16_divisor, read_depth_png16, read_pfm, write_depth_npy, write_depth_png16,
                            write_pfm)
from fmnet.io.flow import color_from_flow, read_flo, write_flo, write_flow_png
from fmnet.io.images import (IMAGE_EXTENSIONS, default_size, image_from_tensor, list_images, parse_size, read_image,
                             read_image_size, read_images, resize_image, tensor_from_image, write_image)
from fmnet.io.intrinsics import intrinsics_from_colmap, intrinsics_from_text, intrinsics_from_values, read_intrinsics
from fmnet.interrupt import Terminated, sigterm_as_interrupt
from fmnet.io.outputs import (atomic_folder, is_result_folder, recover_interrupted, safe_stem, target_tag,
                              upsample_prediction, write_prediction)
from fmnet.io.pointcloud import points_from_depth, read_ply, write_ply
from fmnet.io.poses import (check_colmap_camera_size, colmap_image_name, colmap_relative_poses, consistent_observations,
                            printable_name, read_colmap_model, read_poses_txt, read_tum, write_colmap_model,
                            write_poses_txt, write_tum)
from fmnet.io.visualize import color_from_inverse_depth, inverse_depth_range, summary_image, write_summary

__all__ = [
    # images
    "IMAGE_EXTENSIONS",
    "list_images",
    "read_image",
    "read_image_size",
    "read_images",
    "resize_image",
    "default_size",
    "parse_size",
    "tensor_from_image",
    "image_from_tensor",
    "write_image",
    # intrinsics
    "read_intrinsics",
    "intrinsics_from_values",
    "intrinsics_from_text",
    "intrinsics_from_colmap",
    # depth
    "write_depth_npy",
    "write_pfm",
    "read_pfm",
    "depth_png16_divisor",
    "write_depth_png16",
    "read_depth_png16",
    # flow
    "write_flo",
    "read_flo",
    "color_from_flow",
    "write_flow_png",
    # poses
    "write_poses_txt",
    "read_poses_txt",
    "write_tum",
    "read_tum",
    "write_colmap_model",
    "consistent_observations",
    "printable_name",
    "colmap_image_name",
    "read_colmap_model",
    "colmap_relative_poses",
    "check_colmap_camera_size",
    # point clouds
    "points_from_depth",
    "write_ply",
    "read_ply",
    # pictures
    "inverse_depth_range",
    "color_from_inverse_depth",
    "summary_image",
    "write_summary",
    # everything for one source
    "write_prediction",
    "upsample_prediction",
    "atomic_folder",
    "is_result_folder",
    "recover_interrupted",
    "safe_stem",
    "target_tag",
    "Terminated",
    "sigterm_as_interrupt",
]
