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

    Raises:
        ValueError: descriptors that are not ``(N, D)`` and ``(M, D)`` arrays of one ``D``.
    """
    if desc_src.shape[0] < 2 or desc_tgt.shape[0] < 2:
        return np.zeros((0, 2), np.int64)
    if desc_src.ndim != 2 or desc_tgt.ndim != 2 or desc_src.shape[1] != desc_tgt.shape[1]:
        raise ValueError(f"match_descriptors: descriptors must be (N, D) and (M, D), got {desc_src.shape} and "
                         f"{desc_tgt.shape}")
    nn, d1, d2, nn_back = _nearest_neighbours(desc_src, desc_tgt)
    keep = d1 < ratio * d2
    if mutual:
        keep &= nn_back[nn] == np.arange(len(nn))
    rows = np.flatnonzero(keep)
    return np.stack([rows, nn[rows]], axis=1).astype(np.int64)


def _nearest_neighbours(desc_src: np.ndarray, desc_tgt: np.ndarray, block: int = 1024
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Brute-force L2 nearest neighbours both ways, from one distance matrix computed in row blocks.

    ``|a - b|^2 = |a|^2 + |b|^2 - 2 a.b`` by a matrix product (the same matches as OpenCV's ``BFMatcher`` knn and
    its backward ``match``, 2-4x faster, the memory one ``(block, M)`` slab).

    Returns:
        ``(nn (N,), d1 (N,), d2 (N,), nn_back (M,))``: each source row's nearest target, the distances to its
        nearest and second-nearest targets, and each target's nearest source row.
    """
    A = torch.from_numpy(np.ascontiguousarray(desc_src, dtype=np.float32))
    B = torch.from_numpy(np.ascontiguousarray(desc_tgt, dtype=np.float32))
    na, nb = (A * A).sum(1), (B * B).sum(1)
    N, M = A.shape[0], B.shape[0]
    top_i = torch.empty(N, 2, dtype=torch.int64)
    col_min, col_arg = torch.full((M,), float("inf")), torch.zeros(M, dtype=torch.int64)
    with torch.no_grad():
        for s in range(0, N, block):
            e = min(N, s + block)
            key = torch.addmm(nb[None, :], A[s:e], B.T, alpha=-2.0)  # |b|^2 - 2 a.b: the row's order
            top_i[s:e] = key.topk(2, dim=1, largest=False, sorted=True).indices
            cm, ca = key.add_(na[s:e, None]).min(dim=0)
            better = cm < col_min
            col_min, col_arg = torch.where(better, cm, col_min), torch.where(better, ca + s, col_arg)
    idx = top_i.numpy()
    # the two candidates' distances again, directly in float64: the ratio test does not see the product's rounding
    a = np.asarray(desc_src, dtype=np.float64)[:, None, :]
    d = np.sqrt(((a - np.asarray(desc_tgt, dtype=np.float64)[idx]) ** 2).sum(-1))
    swap = d[:, 1] < d[:, 0]
    idx[swap], d[swap] = idx[swap][:, ::-1], d[swap][:, ::-1]
    return idx[:, 0], d[:, 0], d[:, 1], col_arg.numpy()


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
