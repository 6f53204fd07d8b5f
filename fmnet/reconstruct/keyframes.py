"""Keyframe selection by parallax: a frame becomes a keyframe when its SIFT matches with the last keyframe have moved
far enough (median displacement), and before the matches to it run out.

The selector is streaming (one frame at a time, :meth:`KeyframeSelector.add`), keeps the features of the last
keyframe and of the last candidate only, and says for every frame whether it is a keyframe or why it is skipped.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

__all__ = ["KeyframeConfig", "KeyframeDecision", "KeyframeSelector", "median_displacement"]

log = logging.getLogger("fmnet.reconstruct")


@dataclass(frozen=True)
class KeyframeConfig:
    """Options of the keyframe selection.

    Attributes:
        min_parallax: a frame whose matches with the last keyframe moved less than this (median, as a fraction of
            the image width) is skipped as too close.
        min_matches: a frame with fewer matches than this with the last keyframe cannot be posed against it.
        keep_matches: when a frame has fewer matches than this with the last keyframe, the previous candidate
            (a skipped frame with at least a quarter of ``min_parallax``) becomes a keyframe first (the track would
            otherwise be lost).
        max_gap: at most this many frames are skipped in a row (0 = no limit).
        max_features: SIFT keypoints per frame.
    """

    min_parallax: float = 0.04
    min_matches: int = 40
    keep_matches: int = 100
    max_gap: int = 0
    max_features: int = 3000

    def __post_init__(self) -> None:
        if not self.min_parallax >= 0:
            raise ValueError(f"--min-parallax must be >= 0 (a fraction of the image width), got {self.min_parallax}")
        if self.min_matches < 8:
            raise ValueError(f"min_matches must be at least 8, got {self.min_matches}")
        if self.max_gap < 0:
            raise ValueError(f"--max-gap must be >= 0, got {self.max_gap}")


@dataclass
class KeyframeDecision:
    """What became of a frame.

    Attributes:
        index: the frame's position in the input; ``name``: its file name.
        keyframe: True for a keyframe.
        reason: why it is skipped (None for a keyframe), e.g. ``"parallax 3.1 px < 25.6 px"``.
        parallax_px: median displacement of its matches with the keyframe it was compared to (pixels).
        num_matches: its matches with that keyframe.
        reference: index of that keyframe (None for the first frame).
    """

    index: int
    name: str
    keyframe: bool
    reason: str | None = None
    parallax_px: float | None = None
    num_matches: int | None = None
    reference: int | None = None

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


def median_displacement(kp_a: np.ndarray, kp_b: np.ndarray, matches: np.ndarray) -> float:
    """Median pixel distance between matched keypoints.

    Args:
        kp_a: ``(N, 2)`` keypoints of the first image; ``kp_b``: ``(M, 2)`` of the second.
        matches: ``(K, 2)`` index pairs into them.

    Returns:
        The median displacement in pixels (NaN without matches).
    """
    if len(matches) == 0:
        return float("nan")
    d = kp_b[matches[:, 1]] - kp_a[matches[:, 0]]
    return float(np.median(np.linalg.norm(d, axis=1)))


@dataclass
class _Frame:
    index: int
    name: str
    image: np.ndarray
    features: object
    decision: KeyframeDecision | None = None


@dataclass
class KeyframeSelector:
    """Streaming keyframe selection (see the module docstring).

    Args:
        config: the thresholds.
        width: the images' width in pixels (``min_parallax`` is a fraction of it).

    Use :meth:`add` for each frame in order, then :meth:`finish`; both return the frames that became keyframes
    (as ``(index, name, image, features)``), in order; :attr:`decisions` holds every frame's decision.
    """

    config: KeyframeConfig
    width: int
    decisions: dict = field(default_factory=dict)
    _key: _Frame | None = None
    _candidate: _Frame | None = None
    _gap: int = 0

    @property
    def min_parallax_px(self) -> float:
        return float(self.config.min_parallax * self.width)

    def _features(self, image: np.ndarray):
        from baselines.classic import SiftConfig, sift_features

        return sift_features(image, SiftConfig(max_features=self.config.max_features))

    def _promote(self, frame: _Frame, reason_log: str) -> tuple:
        d = frame.decision or KeyframeDecision(frame.index, frame.name, True)
        d.keyframe, d.reason = True, None
        self.decisions[frame.index] = d
        self._key, self._candidate, self._gap = frame, None, 0
        log.debug("keyframe %s (%s)", frame.name, reason_log)
        return frame.index, frame.name, frame.image, frame.features

    def _compare(self, frame: _Frame) -> tuple[int, float]:
        from baselines.classic import match_descriptors

        key = self._key
        m = match_descriptors(key.features.descriptors, frame.features.descriptors, 0.8, True)
        par = median_displacement(key.features.keypoints, frame.features.keypoints, m)
        frame.decision = KeyframeDecision(frame.index, frame.name, False, None, par, int(len(m)), key.index)
        return int(len(m)), par

    def add(self, index: int, name: str, image: np.ndarray) -> list[tuple]:
        """Decide about one frame.

        Args:
            index: its position in the input; name: its file name; image: ``(H, W, 3)`` uint8.

        Returns:
            The frames that became keyframes now (0, 1 or 2: the previous candidate and this frame).
        """
        frame = _Frame(index, name, image, self._features(image))
        if self._key is None:
            if len(frame.features) < self.config.min_matches:
                self.decisions[index] = KeyframeDecision(index, name, False,
                                                         f"only {len(frame.features)} SIFT keypoints")
                return []
            return [self._promote(frame, "first frame")]
        out = []
        n, par = self._compare(frame)
        cand = self._candidate
        if (n < self.config.keep_matches and cand is not None
                and (cand.decision.parallax_px or 0.0) >= 0.25 * self.min_parallax_px):
            # (a candidate without parallax is the keyframe again: it would not keep the track)
            out.append(self._promote(self._candidate, f"before the matches run out ({n})"))
            n, par = self._compare(frame)
        cfg, min_px = self.config, self.min_parallax_px
        if n < cfg.min_matches:
            frame.decision.reason = (f"only {n} SIFT matches with keyframe {self._key.name} "
                                     f"(< {cfg.min_matches}): cannot be posed")
            self.decisions[index] = frame.decision
            self._gap += 1
            return out
        if par >= min_px or (cfg.max_gap and self._gap >= cfg.max_gap):
            out.append(self._promote(frame, f"parallax {par:.1f} px"))
            return out
        frame.decision.reason = f"parallax {par:.1f} px < {min_px:.1f} px to keyframe {self._key.name}"
        self.decisions[index] = frame.decision
        self._candidate = frame
        self._gap += 1
        return out

    def finish(self) -> list[tuple]:
        """After the last frame: nothing more becomes a keyframe (the last frames too close to the last keyframe
        stay skipped). Returns ``[]``; kept for symmetry with :meth:`add`."""
        self._candidate = None
        return []

    @property
    def keyframe_indices(self) -> list[int]:
        return sorted(i for i, d in self.decisions.items() if d.keyframe)
