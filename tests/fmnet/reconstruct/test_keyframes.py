import numpy as np
import pytest

from fmnet.io import read_image
from fmnet.reconstruct import KeyframeConfig, KeyframeSelector, median_displacement


def _u8(p):
    return (read_image(p) * 255 + 0.5).astype(np.uint8)


def test_median_displacement():
    a = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    b = a + [[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]]
    assert median_displacement(a, b, np.array([[0, 0], [1, 1], [2, 2]])) == pytest.approx(5.0)
    assert np.isnan(median_displacement(a, b, np.zeros((0, 2), int)))


def test_selector_skips_repeats_and_keeps_moving_frames(sequence):
    paths = sequence[0]
    sel = KeyframeSelector(KeyframeConfig(min_parallax=0.02), width=160)
    order = [paths[0], paths[0], paths[1], paths[2], paths[2]]  # repeats have no parallax
    new = [sel.add(i, p.name, _u8(p)) for i, p in enumerate(order)]
    assert [len(n) for n in new] == [1, 0, 1, 1, 0]
    assert sel.keyframe_indices == [0, 2, 3]
    assert "parallax" in sel.decisions[1].reason and sel.decisions[1].parallax_px < 1.0
    assert sel.decisions[2].parallax_px >= sel.min_parallax_px


def test_selector_promotes_the_last_candidate_before_losing_track(sequence):
    paths = sequence[0]
    # every move is below the parallax threshold, but few matches remain with the first keyframe: the previous
    # frame is made a keyframe first
    sel = KeyframeSelector(KeyframeConfig(min_parallax=0.08, keep_matches=10 ** 6), width=160)
    for i, p in enumerate(paths[:3]):
        sel.add(i, p.name, _u8(p))
    assert sel.keyframe_indices == [0, 1]
    assert sel.decisions[1].keyframe and sel.decisions[1].reason is None


def test_selector_reports_frames_without_matches(sequence):
    paths = sequence[0]
    sel = KeyframeSelector(KeyframeConfig(), width=160)
    sel.add(0, paths[0].name, _u8(paths[0]))
    sel.add(1, "blank.png", np.full((120, 160, 3), 128, np.uint8))
    assert not sel.decisions[1].keyframe and "SIFT matches" in sel.decisions[1].reason


def test_keyframe_config_checks():
    with pytest.raises(ValueError, match="min-parallax"):
        KeyframeConfig(min_parallax=-1)
