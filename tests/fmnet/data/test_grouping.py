import numpy as np
import pytest

from fmnet.data import groups_by_baseline, groups_by_gap


class TestGroupsByGap:
    def test_basic(self):
        assert groups_by_gap(5, 2) == [(0, 1), (1, 2), (2, 3), (3, 4)]
        assert groups_by_gap(7, 3, gap=2, stride=2) == [(0, 2, 4), (2, 4, 6)]
        assert groups_by_gap(2, 3) == []

    def test_bad(self):
        with pytest.raises(ValueError, match="num_views"):
            groups_by_gap(5, 1)
        with pytest.raises(ValueError, match="gap"):
            groups_by_gap(5, 2, gap=0)


class TestGroupsByBaseline:
    def _poses(self, xs):
        out = []
        for x in xs:
            T = np.eye(4)
            T[0, 3] = x
            out.append(T)
        return out

    def test_distance_window(self):
        poses = self._poses([0, 0.01, 0.1, 0.2, 0.5, 0.55])
        g = groups_by_baseline(poses, 2, 0.05, 0.3)
        assert g[0] == (0, 2) and all(0.05 <= abs(poses[b][0, 3] - poses[a][0, 3]) <= 0.3 for a, b in g)
        g3 = groups_by_baseline(poses, 3, 0.05, 0.3)
        assert g3[0] == (0, 2, 3)

    def test_rotation_limit_and_missing(self):
        poses = self._poses([0, 0.1, 0.2])
        c, s = np.cos(np.radians(45)), np.sin(np.radians(45))
        poses[1][:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        poses.insert(1, None)
        assert groups_by_baseline(poses, 2, 0.05, 0.3, max_rotation_deg=30)[0] == (0, 3)

    def test_bad(self):
        with pytest.raises(ValueError, match="min_baseline"):
            groups_by_baseline(self._poses([0, 1]), 2, 0.5, 0.1)
