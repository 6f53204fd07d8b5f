"""Real image sequences labelled by the classic pipeline (the *teacher*): dataset format ``teacher``.

The frames of one or more real sequences (any posed-frame loader: ``7scenes``, ``tum``, ``kitti``, ``scannet``,
``colmap``, or ``folder`` = ``images/``, ``poses.txt``, ``K.txt`` and optionally ``depth/``) are split **by frame
range** into a training and a validation part: per sequence, the first ``1 - val_fraction`` of the frames are
training frames and the rest validation frames; a group (source + targets) that spans both parts is dropped, so no
validation frame is ever trained on. A source may also go to one side as a whole (``split = "train"`` / ``"val"``).

Training samples (``labels = "teacher"``) carry the classic pipeline's labels instead of the ground truth:

- ``T_tgt_src``: the teacher's pose (:func:`baselines.classic.estimate_two_view`: SIFT, USAC consensus, 8-point,
  pycolmap refinement and two-view bundle adjustment), solved on the images at their native size; unit translation;
- ``depth``: plane-sweep SGM depth (:func:`baselines.classic.plane_sweep_sgm`) at the network size with that pose,
  0 where the sweep is not confident; in units of the unit translation;
- ``flow``, ``flow_valid``: the rigid flow of that depth and pose, valid where the depth is and the point projects
  into the target.

A pair the teacher fails on (too few matches, unobservable translation, too little confident depth) is skipped,
its reason logged. The teacher's outputs are cached on disk, one ``.npz`` per pair named by a hash of the pair's
pixels, intrinsics, network size and the teacher's options, so a second construction (another run, a resume)
computes nothing. Validation samples (``labels = "ground_truth"``, the default for ``split = "val"``) are the
loaders' own samples of the held-out frames, with their ground truth.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from fmnet.data.ground_truth import flow_from_depth
from fmnet.data.posed_frames import Frame, PosedFramesDataset
from fmnet.data.readers import read_depth_png, read_matrix, read_rgb
from fmnet.data.sample import make_sample

__all__ = ["TeacherConfig", "TeacherDataset", "PosedFolderDataset", "DEFAULT_TEACHER_SOURCES", "teach_pair",
           "split_groups", "default_teacher_cache"]

logger = logging.getLogger(__name__)

_CACHE_VERSION = "teacher-v1"

#: The shared real sets (``/work/shared/data/real`` layout), paths relative to the dataset ``path``.
DEFAULT_TEACHER_SOURCES: Tuple[Dict[str, Any], ...] = (
    {"name": "7scenes", "format": "7scenes", "path": "7scenes_redkitchen", "options": {"gap": 2},
     "val_options": {"gap": 2, "stride": 2}},
    {"name": "hololens", "format": "folder", "path": "hololens_dvmvs", "options": {"gap": 2},
     "val_options": {"gap": 2, "stride": 2}},
    {"name": "kitti", "format": "kitti", "path": "kitti_odometry_stretch", "options": {"gap": 1, "camera": 0},
     "val_options": {"gap": 2, "camera": 0}},
    {"name": "kitti_right", "format": "kitti", "path": "kitti_odometry_stretch",
     "options": {"gap": 2, "camera": 1}, "val_options": {"gap": 2, "camera": 1, "stride": 2}},
    {"name": "tum_rpy", "format": "tum", "path": "tum_fr1_rpy_window", "options": {"gap": 4, "stride": 2},
     "val_options": {"gap": 4, "stride": 2}},
    {"name": "tum_xyz", "format": "tum", "path": "tum_fr1_xyz_pairs", "split": "val"},
    {"name": "scannet", "format": "scannet", "path": "scannet_demo", "split": "train"},
)

_SOURCE_KEYS = {"name", "format", "path", "options", "val_options", "split", "val_fraction", "size", "labels"}
_LABELS = ("teacher", "ground_truth")


def _parse_size(value: Any, what: str) -> Tuple[int, int]:
    """``"WxH"`` or ``(W, H)`` -> ``(W, H)``, multiples of 32 (the network's input sizes)."""
    from fmnet.io.images import parse_size

    try:
        w, h = parse_size(value) if isinstance(value, str) else (int(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"teacher: {what}: expected a size 'WxH' such as '320x96', got {value!r}") from None
    if w <= 0 or h <= 0 or w % 32 or h % 32:
        raise ValueError(f"teacher: {what}: width and height must be positive multiples of 32, got {w}x{h}")
    return w, h


def default_teacher_cache() -> Path:
    """``$FMD_TEACHER_CACHE`` if set, else ``~/.cache/fmd/teacher``."""
    env = os.environ.get("FMD_TEACHER_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "fmd" / "teacher"


@dataclass(frozen=True)
class TeacherConfig:
    """Options of the teacher (part of every cache key).

    Attributes:
        num_planes: plane-sweep planes at the network size.
        min_inliers: skip a pair whose consensus has fewer inliers.
        min_depth_fraction: skip a pair whose confident depth covers less than this share of the pixels.
        depth_percentiles: percentiles of the sparse inlier depths that bound the sweep.
        depth_margin: the sweep covers ``[p_lo / margin, p_hi * margin]``.
        max_cost: plane-sweep matching-cost limit of a confident pixel (``PlaneSweepConfig.max_cost``).
        uniqueness: plane-sweep uniqueness ratio (``PlaneSweepConfig.uniqueness``).
        bundle_adjustment: refine the consensus pose (pycolmap refinement + two-view bundle adjustment).
    """

    num_planes: int = 48
    min_inliers: int = 40
    min_depth_fraction: float = 0.05
    depth_percentiles: Tuple[float, float] = (2.0, 98.0)
    depth_margin: float = 1.5
    max_cost: float = 0.15
    uniqueness: float = 0.01
    bundle_adjustment: bool = True

    @classmethod
    def from_dict(cls, d: Optional[Dict[str, Any]]) -> "TeacherConfig":
        """Config from a mapping of its fields (unknown keys are a ValueError naming them)."""
        d = dict(d or {})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"teacher: unknown option(s) {unknown} (known: {sorted(names)})")
        if "depth_percentiles" in d:
            d["depth_percentiles"] = tuple(float(v) for v in d["depth_percentiles"])
        return cls(**d)


def teach_pair(src_native: torch.Tensor, tgt_native: torch.Tensor, K_native: torch.Tensor, src: torch.Tensor,
               tgt: torch.Tensor, K: torch.Tensor, config: Optional[TeacherConfig] = None) -> Dict[str, Any]:
    """The teacher's labels of one pair: pose at the native size, confident depth at the network size.

    Args:
        src_native, tgt_native: ``(3, H0, W0)`` images in [0, 1] at the size the pose is solved at.
        K_native: ``(3, 3)`` intrinsics of those pixels.
        src, tgt: ``(3, H, W)`` the same views at the network size (same camera, possibly cropped).
        K: ``(3, 3)`` intrinsics of the network-size pixels.
        config: teacher options.

    Returns:
        dict with ``ok`` (bool), ``reason`` (str, empty when ok), ``R (3, 3)``, ``t (3,)`` (unit, float64 numpy),
        ``depth (H, W)`` float32 (0 = not confident), ``num_inliers`` and ``depth_fraction``.
    """
    from baselines.classic import ClassicFailure, PlaneSweepConfig, PoseConfig, estimate_two_view, plane_sweep_sgm

    cfg = config or TeacherConfig()
    H, W = src.shape[-2:]
    out: Dict[str, Any] = {"ok": False, "reason": "", "R": np.eye(3), "t": np.zeros(3),
                           "depth": np.zeros((H, W), np.float32), "num_inliers": 0, "depth_fraction": 0.0}
    pose_cfg = PoseConfig(refine=cfg.bundle_adjustment, min_inliers=min(20, cfg.min_inliers))
    try:
        g = estimate_two_view(src_native, tgt_native, K_native, pose_cfg)
    except ClassicFailure as e:
        out["reason"] = f"pose: {e}"
        return out
    n_in = int(len(g.pts_src))
    out.update(R=g.R.numpy().astype(np.float64), t=g.t.numpy().astype(np.float64), num_inliers=n_in)
    if n_in < cfg.min_inliers:
        out["reason"] = f"pose: {n_in} inliers < min_inliers {cfg.min_inliers}"
        return out
    z = g.depth[g.depth > 0].numpy()
    if len(z) < 8:
        out["reason"] = f"depth: only {len(z)} inliers with a finite depth"
        return out
    lo, hi = np.percentile(z, cfg.depth_percentiles)
    sweep = PlaneSweepConfig(num_planes=cfg.num_planes, max_cost=cfg.max_cost, uniqueness=cfg.uniqueness)
    try:
        depth = plane_sweep_sgm(src, tgt[None], K, g.R[None].double(), g.t[None].double(),
                                min_depth=float(lo) / cfg.depth_margin, max_depth=float(hi) * cfg.depth_margin,
                                config=sweep)
    except ValueError as e:
        out["reason"] = f"depth: {e}"
        return out
    depth = depth.numpy().astype(np.float32)
    frac = float((depth > 0).mean())
    out.update(depth=depth, depth_fraction=frac)
    if frac < cfg.min_depth_fraction:
        out["reason"] = f"depth: confident on {frac:.1%} of the pixels < min_depth_fraction {cfg.min_depth_fraction:g}"
        return out
    out["ok"] = True
    return out


class PosedFolderDataset(PosedFramesDataset):
    """One sequence in a plain folder: ``images/*.png|jpg`` (sorted), ``poses.txt`` (one row-major 4x4
    camera-to-world per line, same order), ``K.txt`` (3x3) and optionally ``depth/`` (16-bit PNGs of the same
    names, ``depth_scale`` units per metre, 0 = invalid); e.g. the DeepVideoMVS HoloLens sample.

    Args:
        path: the folder.
        num_views: views per sample, the source included.
        size: output ``(W, H)`` (None = native).
        depth_scale: depth PNG value per metre.
        **kw: grouping and other options of :class:`PosedFramesDataset`.
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size=(320, 256), depth_scale: float = 1000.0,
                 **kw):
        root = Path(path)
        for name in ("images", "poses.txt", "K.txt"):
            if not (root / name).exists():
                raise FileNotFoundError(f"posed folder {root}: {name} not found (need images/, poses.txt, K.txt)")
        images = sorted(p for p in (root / "images").iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        try:
            poses = np.loadtxt(str(root / "poses.txt"), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{root / 'poses.txt'}: cannot parse poses ({exc})") from None
        if poses.shape[1] != 16 or len(poses) != len(images):
            raise ValueError(f"{root / 'poses.txt'}: need one line of 16 numbers per image ({len(images)} images), "
                             f"got {len(poses)} lines of {poses.shape[1]}")
        K = read_matrix(root / "K.txt", (3, 3))
        frames = []
        for img, T in zip(images, poses.reshape(-1, 4, 4)):
            d = root / "depth" / img.name
            frames.append(Frame(img.stem, functools.partial(read_rgb, str(img)), K, T,
                                functools.partial(read_depth_png, str(d), depth_scale, (0,)) if d.is_file() else None))
        super().__init__({root.name: frames}, num_views=num_views, size=size, **kw)


def _base_dataset(fmt: str, path: Path, num_views: int, size, options: Dict[str, Any]) -> PosedFramesDataset:
    if fmt == "folder":
        return PosedFolderDataset(path, num_views=num_views, size=size, **options)
    from fmnet.data.factory import make_dataset

    if fmt in ("synthetic", "teacher"):
        raise ValueError(f"teacher: a source's format must be a real-data loader, got {fmt!r}")
    ds = make_dataset(fmt, path, num_views=num_views, size=size, **options)
    if not isinstance(ds, PosedFramesDataset):
        raise ValueError(f"teacher: the {fmt!r} loader is not a posed-frames dataset (no frame ranges to split)")
    return ds


def split_groups(ds: PosedFramesDataset, val_fraction: float, part: str) -> Tuple[List[int], Dict[str, Any]]:
    """Indices of ``ds``'s groups lying wholly in the training or validation frames of their sequence.

    Args:
        ds: a posed-frames dataset.
        val_fraction: share of each sequence's frames, at its end, held out for validation.
        part: ``train`` or ``val``.

    Returns:
        ``(indices, record)`` with ``record[sequence] = {"frames", "train_frames": [0, k], "val_frames": [k, n],
        "groups": count in ``part``, "dropped": groups spanning both}``.
    """
    first_val = {seq: int(np.floor(len(frames) * (1.0 - val_fraction) + 1e-9)) for seq, frames in ds.sequences.items()}
    record = {seq: {"frames": len(ds.sequences[seq]), "train_frames": [0, k], "val_frames": [k, len(ds.sequences[seq])],
                    "groups": 0, "dropped": 0} for seq, k in first_val.items()}
    keep = []
    for i, (seq, idx) in enumerate(ds.groups):
        k = first_val[seq]
        in_train, in_val = max(idx) < k, min(idx) >= k
        if not in_train and not in_val:
            record[seq]["dropped"] += 1
        elif (part == "train") == in_train:
            keep.append(i)
            record[seq]["groups"] += 1
    return keep, record


def _hash_arrays(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, torch.Tensor):
            p = p.detach().cpu().numpy()
        if isinstance(p, np.ndarray):
            h.update(str(p.shape).encode())
            h.update(np.ascontiguousarray(p, dtype=np.float32).tobytes())
        else:
            h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


class TeacherDataset(Dataset):
    """Real sequences split by frame range, labelled by the classic pipeline (module docstring).

    Args:
        path: root the sources' relative paths are resolved against (e.g. ``/work/shared/data/real``).
        num_views: views per sample; 2 for ``labels = "teacher"`` (the teacher labels pairs).
        size: network size ``(W, H)``.
        sources: list of ``{name, format, path, options, val_options, split, val_fraction, size, labels}`` tables
            (``format`` one of the posed-frame loaders or ``folder``; ``options`` their keyword arguments, e.g.
            ``gap``; ``val_options`` replace them for the validation part; ``split`` = ``frames`` (default),
            ``train`` or ``val``; ``size`` = this source's network size ``"WxH"`` instead of ``size``, e.g. a
            driving aspect ``"320x96"`` for KITTI; ``labels`` = this source's labels instead of ``labels``, e.g.
            the ground truth of the sets that have depth and the teacher's for one without);
            default :data:`DEFAULT_TEACHER_SOURCES`.
        only: names of the sources to use (default all).
        split: ``train`` or ``val``.
        val_fraction: share of each sequence's frames held out at its end (per source overridable).
        labels: ``teacher`` or ``ground_truth``; default ``teacher`` for ``train``, ``ground_truth`` for ``val``.
        teacher: :class:`TeacherConfig` fields.
        cache_dir: folder of the cached teacher outputs (default :func:`default_teacher_cache`).
        mix: optional ``{share, options, sizes}``: mix generated scenes (``SyntheticDataset(**options)``, its
            ``length`` the number of generated items) with the real samples, which are repeated so that they make
            up ``share`` of the items (``share`` in (0, 1)); ``sizes`` (default ``[size]``) splits the generated
            items evenly over several network sizes (one generator each, seeds ``seed + 7919 k``).

    With several sizes (a source's ``size``, ``mix.sizes``) the items differ in size: :meth:`size_of` tells an
    item's size without loading it, so a batch sampler can group them
    (:class:`fmnet.train.data.SizeGroupedBatches`).
        progress: show a progress bar while the teacher runs.
    """

    def __init__(self, path: Union[str, Path], num_views: int = 2, size: Tuple[int, int] = (320, 256),
                 sources: Optional[Sequence[Dict[str, Any]]] = None, only: Optional[Sequence[str]] = None,
                 split: str = "train", val_fraction: float = 0.3, labels: Optional[str] = None,
                 teacher: Optional[Dict[str, Any]] = None, cache_dir: Optional[Union[str, Path]] = None,
                 mix: Optional[Dict[str, Any]] = None, progress: bool = True):
        if split not in ("train", "val"):
            raise ValueError(f"teacher: split must be 'train' or 'val', got {split!r}")
        labels = labels or ("teacher" if split == "train" else "ground_truth")
        if labels not in _LABELS:
            raise ValueError(f"teacher: labels must be 'teacher' or 'ground_truth', got {labels!r}")
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"teacher: val_fraction must be in (0, 1), got {val_fraction}")
        root = Path(path)
        if not root.exists():
            raise FileNotFoundError(f"teacher: data root not found: {root}")
        self.split, self.labels, self.size, self.num_views = split, labels, (int(size[0]), int(size[1])), num_views
        self.config = TeacherConfig.from_dict(teacher)
        self.cache_dir = Path(cache_dir) if cache_dir else default_teacher_cache()
        srcs = [dict(s) for s in (sources if sources is not None else DEFAULT_TEACHER_SOURCES)]
        for s in srcs:
            unknown = sorted(set(s) - _SOURCE_KEYS)
            if unknown or not {"name", "format", "path"} <= set(s):
                raise ValueError(f"teacher: a source needs name, format and path (optional {sorted(_SOURCE_KEYS)}), "
                                 f"got keys {sorted(s)}")
            own = s.get("labels", labels)
            if own not in _LABELS:
                raise ValueError(f"teacher: source {s['name']!r}: labels must be 'teacher' or 'ground_truth', "
                                 f"got {own!r}")
            if own == "teacher" and num_views != 2:
                raise ValueError(f"teacher: the teacher labels pairs, so num_views must be 2 with labels='teacher' "
                                 f"(got {num_views}, source {s['name']!r}); use labels='ground_truth' for more views")
        if only is not None:
            names = {s["name"] for s in srcs}
            missing = sorted(set(only) - names)
            if missing:
                raise ValueError(f"teacher: only names unknown source(s) {missing} (known: {sorted(names)})")
            srcs = [s for s in srcs if s["name"] in set(only)]
        self.split_record: Dict[str, Any] = {}
        self.skipped: List[Tuple[str, str]] = []
        self._items: List[Tuple[str, PosedFramesDataset, int, Optional[str]]] = []
        self._item_sizes: List[Tuple[int, int]] = []
        for s in srcs:
            self._add_source(root, s, val_fraction, progress)
        if not self._items:
            raise ValueError(f"teacher: no {split} samples from sources {[s['name'] for s in srcs]} "
                             f"({len(self.skipped)} skipped by the teacher)")
        self._write_split_record()
        self.mix: List[Dataset] = []
        self._mix_sizes: List[Tuple[int, int]] = []
        self._n_real = len(self._items)
        if mix:
            from fmnet.data.synthetic import SyntheticDataset

            unknown = sorted(set(mix) - {"share", "options", "sizes"})
            share = float(mix.get("share", 0.5))
            if unknown or not 0.0 < share < 1.0:
                raise ValueError(f"teacher.mix: needs share in (0, 1) and options (optional sizes; got keys "
                                 f"{sorted(mix)}, share {share})")
            sizes = [_parse_size(v, f"mix.sizes[{k}]") for k, v in enumerate(mix.get("sizes") or [self.size])]
            options = dict(mix.get("options", {}))
            total = 0
            for k, sz in enumerate(sizes):
                opts = dict(options)
                if len(sizes) > 1:
                    if "length" in opts:
                        opts["length"] = max(1, int(opts["length"]) // len(sizes))
                    opts["seed"] = int(opts.get("seed", 0)) + 7919 * k
                part = SyntheticDataset(num_views=num_views, size=sz, **opts)
                self.mix.append(part)
                self._mix_sizes.append(sz)
                total += len(part)
            self._n_real = max(len(self._items), int(np.ceil(total * share / (1.0 - share))))

    def _add_source(self, root: Path, s: Dict[str, Any], val_fraction: float, progress: bool) -> None:
        name, where = s["name"], s.get("split", "frames")
        if where not in ("frames", "train", "val"):
            raise ValueError(f"teacher: source {name!r}: split must be 'frames', 'train' or 'val', got {where!r}")
        if where != "frames" and where != self.split:
            self.split_record[name] = {"split": where, "groups": 0}
            return
        path = root / s["path"]
        opts = dict(s.get("val_options", s.get("options", {})) if self.split == "val" else s.get("options", {}))
        size = _parse_size(s["size"], f"source {name!r}: size") if "size" in s else self.size
        labels = s.get("labels", self.labels)
        teach = labels == "teacher"
        if teach:
            opts.setdefault("with_flow", False)
        net = _base_dataset(s["format"], path, self.num_views, size, opts)
        if where == "frames":
            keep, record = split_groups(net, float(s.get("val_fraction", val_fraction)), self.split)
        else:
            keep = list(range(len(net)))
            record = {seq: {"frames": len(f), "groups": sum(g[0] == seq for g in net.groups)}
                      for seq, f in net.sequences.items()}
        self.split_record[name] = {"split": where, "format": s["format"], "path": str(path), "options": opts,
                                   "labels": labels, "sequences": record, "groups": len(keep)}
        if size != self.size:
            self.split_record[name]["size"] = list(size)
        if not teach:
            self._items.extend((name, net, i, None) for i in keep)
            self._item_sizes.extend(size for _ in keep)
            return
        native = _base_dataset(s["format"], path, self.num_views, None, dict(opts, with_flow=False))
        n_ok = 0
        for i in tqdm(keep, desc=f"teacher {name}", disable=not progress, leave=False):
            key, res = self._teach(native, net, i, size)
            seq, idx = net.groups[i]
            label = f"{name}:{seq}/{'-'.join(str(j) for j in idx)}"
            if res is None:
                self._items.append((name, net, i, key))
                self._item_sizes.append(size)
                n_ok += 1
            else:
                self.skipped.append((label, res))
                logger.info("teacher: skipped %s: %s", label, res)
        self.split_record[name]["teacher_ok"] = n_ok
        self.split_record[name]["teacher_skipped"] = len(keep) - n_ok
        logger.info("teacher: %s: %d of %d %s pairs labelled", name, n_ok, len(keep), self.split)

    def _teach(self, native: PosedFramesDataset, net: PosedFramesDataset, i: int,
               size: Tuple[int, int]) -> Tuple[str, Optional[str]]:
        """Cache key of group ``i`` (network size ``size``) and None when the teacher labelled it, else the reason
        it did not."""
        s0, s1 = native[i], net[i]
        cfg = dataclasses.asdict(self.config)
        key = _hash_arrays(_CACHE_VERSION, s0["source"], s0["targets"], s0["K"], s1["K"], list(size), cfg)
        f = self.cache_dir / f"{key}.npz"
        if f.is_file():
            with np.load(f) as z:
                return key, None if bool(z["ok"]) else str(z["reason"])
        res = teach_pair(s0["source"], s0["targets"][0], s0["K"], s1["source"], s1["targets"][0], s1["K"],
                         self.config)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(f".tmp{os.getpid()}.npz")
        np.savez_compressed(tmp, ok=res["ok"], reason=res["reason"], R=res["R"], t=res["t"], depth=res["depth"],
                            num_inliers=res["num_inliers"], depth_fraction=res["depth_fraction"],
                            config=json.dumps(cfg), name=str(s1["name"]))
        os.replace(tmp, f)
        return key, None if res["ok"] else res["reason"]

    def _write_split_record(self) -> None:
        rec = {"split": self.split, "labels": self.labels, "size": list(self.size), "sources": self.split_record,
               "skipped": self.skipped}
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
            key = _hash_arrays(json.dumps(rec, sort_keys=True, default=str))[:12]
            (self.cache_dir / f"split_{self.split}_{key}.json").write_text(json.dumps(rec, indent=1, default=str))
        except OSError as e:  # a read-only cache must not stop validation
            logger.warning("teacher: could not write the split record to %s: %s", self.cache_dir, e)
        logger.info("teacher: %s split: %s", self.split,
                    {k: v.get("groups", 0) for k, v in self.split_record.items()})

    def ground_truth(self, index: int) -> Tuple[str, Dict[str, object]]:
        """The source name and the loader's own sample (ground truth) of real item ``index``, e.g. to measure
        the teacher (``bench/teacher_accuracy.py``)."""
        if not 0 <= index < self._n_real:
            raise IndexError(f"index {index} is not a real item (0..{self._n_real - 1})")
        name, net, i, _ = self._items[index % len(self._items)]
        return name, net[i]

    def __len__(self) -> int:
        return self._n_real + sum(len(m) for m in self.mix)

    def _locate(self, index: int) -> Tuple[int, int]:
        """``(part, local index)``: part -1 = the real items, ``k >= 0`` = the ``k``-th generated part."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for a dataset of {len(self)} samples")
        index %= len(self)
        if index < self._n_real:
            return -1, index % len(self._items)
        index -= self._n_real
        for k, m in enumerate(self.mix):
            if index < len(m):
                return k, index
            index -= len(m)
        raise AssertionError("unreachable: the index was checked against len(self)")

    @property
    def sizes(self) -> List[Tuple[int, int]]:
        """The distinct network sizes ``(W, H)`` of the items, sorted."""
        return sorted(set(self._item_sizes) | set(self._mix_sizes))

    def size_of(self, index: int) -> Tuple[int, int]:
        """The network size ``(W, H)`` of item ``index``, without loading it."""
        part, i = self._locate(index)
        return self._item_sizes[i] if part < 0 else self._mix_sizes[part]

    def __getitem__(self, index: int) -> Dict[str, object]:
        part, j = self._locate(index)
        if part >= 0:
            return self.mix[part][j]
        _, net, i, key = self._items[j]
        sample = net[i]
        if key is None:
            return sample
        with np.load(self.cache_dir / f"{key}.npz") as z:
            R, t, depth = z["R"], z["t"], z["depth"]
        T = torch.eye(4, dtype=torch.float64)
        T[:3, :3], T[:3, 3] = torch.from_numpy(R), torch.from_numpy(t)
        d = torch.from_numpy(depth).to(torch.float64)[None, None]
        flow, valid = flow_from_depth(d, sample["K"].to(torch.float64)[None], T[None], None)
        valid = valid * (d > 0)
        # the loaders' resampling can overshoot [0, 1] by a rounding error
        return make_sample(sample["source"].clamp(0, 1), sample["targets"].clamp(0, 1), sample["K"], T[None],
                           f"teacher:{sample['name']}", depth=d[0], flow=flow, flow_valid=valid)
