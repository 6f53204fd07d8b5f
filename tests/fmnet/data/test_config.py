import pytest

from fmnet.data import GeneratorConfig


class TestGeneratorConfig:
    def test_defaults(self):
        c = GeneratorConfig()
        assert c.size == (320, 256) and c.num_views == 2
        assert set(c.scene_kinds) == {"room", "street", "field"}

    def test_frozen_and_replace(self):
        c = GeneratorConfig()
        with pytest.raises(Exception):
            c.size = (64, 64)  # type: ignore[misc]
        d = c.replace(size=(64, 48), num_views=4)
        assert d.size == (64, 48) and d.num_views == 4 and c.size == (320, 256)

    def test_to_dict(self):
        d = GeneratorConfig().to_dict()
        assert d["size"] == [320, 256] and isinstance(d["fov_deg"], list)

    @pytest.mark.parametrize("bad", [
        {"size": (4, 4)}, {"num_views": 0}, {"scene_kinds": ("moon",)}, {"motions": ()},
        {"fov_deg": (80.0, 60.0)}, {"fov_deg": (0.5, 60.0)}, {"min_overlap": 1.0}, {"texture_size": 100},
        {"num_textures": 2}, {"occlusion_tolerance": 0.0}, {"baseline": (0.5, 0.1)},
    ])
    def test_bad(self, bad):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GeneratorConfig(**bad)
