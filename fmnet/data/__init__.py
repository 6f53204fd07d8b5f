"""Datasets of fmnet: the synthetic SfM generator and loaders for real datasets (one sample contract)."""

from fmnet.data.config import GeneratorConfig
from fmnet.data.generator import SceneFrames, SceneGenerator, scene_seed
from fmnet.data.ground_truth import flow_from_depth
from fmnet.data.sample import SAMPLE_KEYS, check_depth, check_rotation, check_sample, make_sample, sample_from_views
from fmnet.data.synthetic import SyntheticDataset
from fmnet.data.factory import DATASET_FORMATS, make_dataset

__all__ = [
    "GeneratorConfig", "SceneFrames", "SceneGenerator", "scene_seed", "flow_from_depth",
    "SAMPLE_KEYS", "check_depth", "check_rotation", "check_sample", "make_sample", "sample_from_views",
    "SyntheticDataset", "DATASET_FORMATS", "make_dataset",
]
