"""SIFT keypoints (OpenCV) and descriptor matching with Lowe's ratio test and an optional mutual check."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from baselines.classic._inputs import gray_tensor_to_uint8, image_to_gray_tensor


@dataclass(frozen=True)
class SiftConfig:
    """Options of SIFT detection and matching.

    Attributes:
        max_features: keep at most this many keypoints per image (strongest first); 0 keeps all.
        contrast_threshold: OpenCV SIFT contrast threshold (lower finds more keypoints in weak texture).
        ratio: Lowe's ratio test threshold on the nearest / second-nearest descriptor distance.
        mutual: keep only matches that are also nearest neighbours from the target to the source.
        root_sift: use RootSIFT descriptors (L1-normalise, square root), which match more reliably.
    """

    max_features: int = 8000
    contrast_threshold: float = 0.02
    ratio: float = 0.8
    mutual: bool = True
    root_sift: bool = True


@dataclass(frozen=True)
class SiftFeatures:
    """Keypoints and descriptors of one image.

    Attributes:
        keypoints: ``(N, 2)`` float64 pixel positions (u, v), pixel centres at integer coordinates.
        descriptors: ``(N, 128)`` float32 descriptors.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])


def sift_features(image: np.ndarray | torch.Tensor, config: SiftConfig | None = None) -> SiftFeatures:
    """Detect SIFT keypoints and compute their descriptors.

    Args:
        image: ``(H, W, 3)`` uint8 array or ``(3, H, W)`` float tensor in [0, 1].
        config: detection options; defaults to ``SiftConfig()``.

    Returns:
        The keypoints ``(N, 2)`` and descriptors ``(N, 128)``; N may be 0 (textureless image).
    """
    config = config or SiftConfig()
    gray = gray_tensor_to_uint8(image_to_gray_tensor(image, "image"))
    sift = cv2.SIFT_create(nfeatures=max(0, int(config.max_features)), contrastThreshold=config.contrast_threshold)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return SiftFeatures(np.zeros((0, 2), np.float64), np.zeros((0, 128), np.float32))
    pts = np.array([kp.pt for kp in kps], dtype=np.float64)
    desc = desc.astype(np.float32)
    if config.root_sift:
        desc = np.sqrt(desc / (np.abs(desc).sum(axis=1, keepdims=True) + 1e-7))
    return SiftFeatures(pts, desc)


def match_descriptors(desc_src: np.ndarray, desc_tgt: np.ndarray, ratio: float = 0.8,
                      mutual: bool = True) -> np.ndarray:
    """Match descriptors by nearest neighbour with Lowe's ratio test.

    Args:
        desc_src: ``(N, D)`` float32 source descriptors.
        desc_tgt: ``(M, D)`` float32 target descriptors.
        ratio: keep a match when ``d1 < ratio * d2`` (nearest and second-nearest target distances).
        mutual: also require the source descriptor to be the target's nearest neighbour.

    Returns:
        ``(K, 2)`` int64 array of (source index, target index) pairs.
    """
    if desc_src.shape[0] < 2 or desc_tgt.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    knn = matcher.knnMatch(desc_src, desc_tgt, k=2)
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if not pairs:
        return np.zeros((0, 2), np.int64)
    out = np.array(pairs, dtype=np.int64)
    if mutual:
        back = matcher.match(desc_tgt, desc_src)
        nn_back = np.full(desc_tgt.shape[0], -1, np.int64)
        for m in back:
            nn_back[m.queryIdx] = m.trainIdx
        out = out[nn_back[out[:, 1]] == out[:, 0]]
    return out


def sift_matches(img_src: np.ndarray | torch.Tensor, img_tgt: np.ndarray | torch.Tensor,
                 config: SiftConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """SIFT correspondences between two images.

    Args:
        img_src: source image, ``(H, W, 3)`` uint8 or ``(3, H, W)`` float in [0, 1].
        img_tgt: target image, same formats.
        config: detection and matching options.

    Returns:
        ``(pts_src (K, 2), pts_tgt (K, 2))`` float64 pixel coordinates of the matches.
    """
    config = config or SiftConfig()
    f_src = sift_features(img_src, config)
    f_tgt = sift_features(img_tgt, config)
    idx = match_descriptors(f_src.descriptors, f_tgt.descriptors, config.ratio, config.mutual)
    return f_src.keypoints[idx[:, 0]], f_tgt.keypoints[idx[:, 1]]
