"""fmnet.data: the synthetic SfM generator and loaders for real datasets, all yielding one sample contract.

Every dataset yields dicts with ``source (3,H,W)``, ``targets (N,3,H,W)``, ``K (3,3)``, ``T_tgt_src (N,4,4)``,
``depth (1,H,W)`` (zeros if unknown), ``flow (N,2,H,W)``, ``flow_valid (N,1,H,W)`` (zeros if unknown),
``view_valid (N,) bool``, ``has_depth``, ``has_flow``, ``has_pose`` (bools) and ``name`` (str); float32, RGB in
[0, 1]. ``num_views`` always counts all views, the source included: ``N = num_views - 1`` targets.
See docs/datasets.md.
"""

from fmnet.extras import require_extra

require_extra("cli", "fmnet.data")

from fmnet.data.colmap import ColmapDataset, frames_from_colmap
from fmnet.data.config import MOTION_KINDS, SCENE_KINDS, GeneratorConfig
from fmnet.data.demon import DeMoNDataset, camera_from_demon, read_lz4half_depth, write_demon_view
from fmnet.data.factory import DATASET_FORMATS, make_dataset
from fmnet.data.generator import SceneFrames, SceneGenerator, scene_seed
from fmnet.data.ground_truth import flow_from_depth
from fmnet.data.grouping import groups_by_baseline, groups_by_gap
from fmnet.data.gta import GTASfMDataset, read_gta_frame_count, write_gta_file
from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.raycast import ShadowMap, ray_directions, render_views, shadow_map_from_scene
from fmnet.data.readers import check_pose_matrix, decode_rgb, read_depth_png, read_matrix, read_rgb
from fmnet.data.sample import SAMPLE_KEYS, check_depth, check_rotation, check_sample, make_sample, sample_from_views
from fmnet.data.scannet import ScanNetDataset
from fmnet.data.kitti import KITTIOdometryDataset, read_kitti_calib, read_kitti_poses
from fmnet.data.nerf import NERF_TO_OPENCV, NerfDataset, cam2world_from_nerf, frames_from_nerf
from fmnet.data.scene import Scene, points_inside, sample_scene
from fmnet.data.sevenscenes import SEVEN_SCENES_K, SevenScenesDataset
from fmnet.data.synthetic import SyntheticDataset
from fmnet.data.textures import TextureBank, procedural_texture, texture_bank
from fmnet.data.trajectory import intrinsics_from_fov, look_at, target_pose
from fmnet.data.transforms import PhotometricAugmentation, resize_crop, resize_depth
from fmnet.data.tum import TUM_K, TUMDataset, associate, pose_from_tum, read_tum_list

__all__ = [
    # sample contract
    "SAMPLE_KEYS", "make_sample", "sample_from_views", "check_sample", "check_rotation", "check_depth",
    "flow_from_depth",
    # factory
    "DATASET_FORMATS", "make_dataset",
    # generator
    "GeneratorConfig", "SCENE_KINDS", "MOTION_KINDS", "SceneGenerator", "SceneFrames", "scene_seed",
    "SyntheticDataset", "Scene", "sample_scene", "points_inside", "TextureBank", "texture_bank",
    "procedural_texture", "ShadowMap", "shadow_map_from_scene", "render_views", "ray_directions", "look_at",
    "intrinsics_from_fov", "target_pose",
    # loaders
    "Frame", "PosedFramesDataset", "GTASfMDataset", "write_gta_file", "read_gta_frame_count", "DeMoNDataset",
    "read_lz4half_depth", "write_demon_view", "camera_from_demon", "TUMDataset", "TUM_K", "pose_from_tum",
    "read_tum_list", "associate", "SevenScenesDataset", "SEVEN_SCENES_K", "ScanNetDataset", "KITTIOdometryDataset", "read_kitti_calib", "read_kitti_poses", "ColmapDataset",
    "frames_from_colmap", "NerfDataset", "frames_from_nerf", "cam2world_from_nerf", "NERF_TO_OPENCV",
    # grouping, transforms, readers
    "groups_by_gap", "groups_by_baseline", "resize_crop", "resize_depth", "PhotometricAugmentation",
    "read_rgb", "decode_rgb", "read_depth_png", "read_matrix", "check_pose_matrix",
]
