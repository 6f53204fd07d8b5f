"""On-the-fly synthetic training data: a map-style dataset whose item ``i`` is the scene of a fixed seed."""

from __future__ import annotations

from typing import Callable, Dict, Optional, Tuple

from torch.utils.data import Dataset

from fmnet.data.config import GENERATOR_PRESETS, GeneratorConfig
from fmnet.data.generator import SceneGenerator, scene_seed

__all__ = ["SyntheticDataset"]


class SyntheticDataset(Dataset):
    """Rendered scenes with full ground truth, generated when indexed (no disk).

    Item ``i`` is scene ``scene_seed(seed, offset + i)``, so the same index always gives the same sample, in any
    DataLoader worker and after a resume; use ``offset`` (e.g. ``epoch * length``) for fresh scenes per epoch.

    Args:
        length: number of items.
        num_views: views per sample, the source included (``N = num_views - 1`` targets).
        size: image size ``(W, H)``.
        seed: base seed.
        offset: index offset added before seeding.
        config: generator options; ``num_views`` and ``size`` override its fields.
        transform: optional callable applied to each sample dict (e.g. :class:`PhotometricAugmentation`).
        preset: generator preset when ``config`` is None: ``"default"``, ``"wide"`` (the training distribution
            of the generalisation work) or ``"heldout"`` (its validation configuration); see
            :class:`~fmnet.data.config.GeneratorConfig`.
        generator: optional mapping of :class:`~fmnet.data.config.GeneratorConfig` fields changed on top of the
            preset or ``config`` (lists become tuples; e.g. ``{"motions": ["forward", "forward", "pan"]}``: motions
            are drawn uniformly from the tuple, so repeating a kind weights it up). Unknown fields are refused.
    """

    def __init__(self, length: int = 10000, num_views: int = 2, size: Tuple[int, int] = (320, 256), seed: int = 0,
                 offset: int = 0, config: Optional[GeneratorConfig] = None,
                 transform: Optional[Callable[[Dict[str, object]], Dict[str, object]]] = None,
                 preset: str = "default", generator: Optional[Dict[str, object]] = None):
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}")
        if num_views < 2:
            raise ValueError(f"num_views counts all views (source + targets) and must be >= 2, got {num_views}")
        if offset < 0:
            raise ValueError(f"offset must be >= 0, got {offset}")
        if preset not in GENERATOR_PRESETS:
            raise ValueError(f"preset must be one of {sorted(GENERATOR_PRESETS)}, got {preset!r}")
        if config is not None and preset != "default":
            raise ValueError("give either config or preset, not both")
        base = GENERATOR_PRESETS[preset]() if config is None else config
        if generator:
            if not isinstance(generator, dict):
                raise ValueError(f"generator must be a mapping of GeneratorConfig fields, got {type(generator).__name__}")
            reserved = sorted({"size", "num_views"} & set(generator))
            if reserved:
                raise ValueError(f"generator: {reserved} are set by the size and num_views arguments, not here")
            fields = set(base.to_dict()) - {"size", "num_views"}
            unknown = sorted(set(generator) - fields)
            if unknown:
                raise ValueError(f"generator: unknown GeneratorConfig fields {unknown} (known: {sorted(fields)})")
            base = base.replace(**{k: tuple(v) if isinstance(v, list) else v for k, v in generator.items()})
        self.config = base.replace(num_views=int(num_views), size=(int(size[0]), int(size[1])))
        self.length = int(length)
        self.seed = int(seed)
        self.offset = int(offset)
        self.transform = transform
        self._generator: Optional[SceneGenerator] = None  # built lazily, once per worker process

    @property
    def generator(self) -> SceneGenerator:
        if self._generator is None:
            self._generator = SceneGenerator(self.config)
        return self._generator

    def __len__(self) -> int:
        return self.length

    def scene_seed(self, index: int) -> int:
        """The scene seed of item ``index``."""
        return scene_seed(self.seed, self.offset + index)

    def __getitem__(self, index: int) -> Dict[str, object]:
        if not -self.length <= index < self.length:
            raise IndexError(f"index {index} out of range for SyntheticDataset of length {self.length}")
        index = index % self.length
        s = self.scene_seed(index)
        sample = self.generator.sample(s, name=f"synthetic/{self.seed}/{self.offset + index}")
        return self.transform(sample) if self.transform is not None else sample

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_generator"] = None  # workers rebuild the (cached) texture bank instead of pickling it
        return state
