"""Shared pieces of ``fmd eval`` and ``fmd compare``: dataset and method options, and the evaluation run."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any, Callable, Optional

from fmnet.data.factory import DATASET_FORMATS

__all__ = ["FORMATS", "METHODS", "METHOD_FACTORIES", "add_data_arguments", "parse_views", "parse_options",
           "build_methods", "parse_methods", "run_evaluation", "write_records", "dataset_options",
           "check_dataset_options"]

log = logging.getLogger("fmd.eval")

FORMATS = DATASET_FORMATS
# METHODS, the built-in method names, is tuple(METHOD_FACTORIES) (below build_methods' factories).


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    """Dataset, size, sample-limit, weights and device options."""
    p.add_argument("--format", required=True, choices=FORMATS, help="dataset loader")
    p.add_argument("--data", default=None, help="dataset path (not needed for --format synthetic)")
    p.add_argument("--size", default="320x256", help="evaluation size WxH (default 320x256)")
    p.add_argument("--limit", type=int, default=None, metavar="K", help="evaluate the first K samples only")
    p.add_argument("--bootstrap", type=int, default=1000, metavar="N",
                   help="bootstrap draws (resampling samples) of the 95%% interval of every figure (default 1000; "
                        "0: no intervals)")
    p.add_argument("--bootstrap-seed", type=int, default=0, metavar="S", help="seed of the bootstrap (default 0)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="extra make_dataset keyword argument, TOML-typed (e.g. seed=1000 for synthetic)")
    p.add_argument("--weights", default=None, help="FMD weights: an FMD.save file, a training checkpoint or a "
                   "run folder (default: the shipped fmnet/weights/fmd_default.pt)")
    p.add_argument("--device", default="cpu", help="device of the network (cpu, cuda, cuda:K)")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="fp32",
                   help="precision of the network: fp32 (default: the published tables), bf16 (autocast, geometry "
                        "in float32) or auto (bf16 where the CPU has AMX or AVX-512 bf16 / the GPU has bf16, "
                        "else fp32: FMD.predict's default)")
    p.add_argument("--working-size", choices=("auto", "none"), default="auto",
                   help="the network methods' FMD.predict working size: auto (default: inputs of more than about "
                        "320x256 pixels are shrunk to that) or none (the network runs at --size)")
    p.add_argument("--pose-refine", choices=("tracks", "none"), default=None,
                   help="the network methods' FMD.predict pose_refine: tracks (the default: the pose solved on "
                        "corner tracks at the images' own size, started from the network's flow) or none (the "
                        "network's own pose)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")


def parse_views(text: str) -> list[int]:
    """``"2,4,6"`` -> ``[2, 4, 6]`` (each >= 2)."""
    try:
        views = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--views: expected comma-separated integers such as 2,4,6, got {text!r}") from None
    if not views or any(v < 2 for v in views):
        raise ValueError(f"--views: every number of views must be >= 2 (source + targets), got {text!r}")
    return views


def parse_options(items: list[str]) -> dict[str, Any]:
    """``["seed=3", "scene=room"]`` -> ``{"seed": 3, "scene": "room"}`` (values parsed as TOML, else strings)."""
    from fmnet.train.config import tomllib

    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--option: expected KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = tomllib.loads(f"v = {v}")["v"]
        except tomllib.TOMLDecodeError:
            out[k.strip()] = v
    return out


MethodFactory = Callable[[Optional[str], str, str], Callable]


def _fmd_factory(gt_pose: bool = False, classic_poses: bool = False,
                 motion_prior: str | None = None, derotate: int = 0) -> MethodFactory:
    """``FMDMethod`` of the weights; given the true poses (``gt_pose``) or the classic pipeline's, or with a
    motion prior (``FMD.predict``'s ``motion_prior``), or with derotated passes (its ``derotate``)."""
    def factory(weights: str | None, device: str, precision: str) -> Callable:
        from fmnet.evaluate import FMDMethod
        from fmnet.model import load_any_model

        pose_method = None
        if classic_poses:
            from baselines.classic import ClassicConfig, ClassicMethod

            pose_method = ClassicMethod(ClassicConfig(depth=False))
        model = load_any_model(weights, device=device)
        model.default_precision = precision  # FMD.predict's precision (fmnet/precision.py)
        return FMDMethod(model, device=device, gt_pose=gt_pose, pose_method=pose_method, motion_prior=motion_prior,
                         derotate=derotate)

    return factory


def _fmd_auto(weights: str | None, device: str, precision: str) -> Callable:
    """The default pipeline (``fmd infer --poses auto``): ``fmnet.pipeline.auto.AutoMethod``."""
    from fmnet.model import load_any_model
    from fmnet.pipeline.auto import AutoMethod

    model = load_any_model(weights, device=device)
    return AutoMethod(model, precision=precision)


def _classic(weights: str | None, device: str, precision: str) -> Callable:
    from baselines.classic import ClassicMethod

    return ClassicMethod()


def _colmap(weights: str | None, device: str, precision: str) -> Callable:
    from baselines.colmap import ColmapMethod

    return ColmapMethod()


def _trivial(weights: str | None, device: str, precision: str) -> Callable:
    from fmnet.evaluate import TrivialMethod

    return TrivialMethod()


# The built-in methods: name -> factory(weights, device, precision) -> method callable (imports lazily). A new
# built-in method is one entry here; METHODS follows.
METHOD_FACTORIES: dict[str, MethodFactory] = {
    "fmd": _fmd_factory(),
    "fmd-auto": _fmd_auto,
    "fmd-gtpose": _fmd_factory(gt_pose=True),
    "fmd-classic": _fmd_factory(classic_poses=True),
    "fmd-forward": _fmd_factory(motion_prior="forward"),
    "fmd-derotate": _fmd_factory(derotate=2),
    "classic": _classic,
    "colmap": _colmap,
    "trivial": _trivial,
}
METHODS = tuple(METHOD_FACTORIES)


def _known_methods() -> str:
    from fmnet.evaluate import method_entry_points

    eps = [n for n in method_entry_points() if n not in METHOD_FACTORIES]
    return ", ".join(METHODS) + (f"; entry points: {', '.join(eps)}" if eps else "") + \
        "; or module:callable"


def build_methods(names: list[str], weights: str | None, device: str,
                  precision: str = "fp32", working_size: str = "auto",
                  pose_refine: str | None = None) -> dict[str, Callable]:
    """Method callables by name, in order.

    A name is a built-in method (:data:`METHOD_FACTORIES`: ``fmd`` = ``FMDMethod`` (the network's own poses),
    ``fmd-auto`` = ``fmnet.pipeline.auto.AutoMethod`` (the default pipeline of ``fmd infer``),
    ``fmd-gtpose`` = ``FMDMethod``
    given the ground-truth poses, ``fmd-classic`` = ``FMDMethod`` given the classic pipeline's poses,
    ``fmd-forward`` = ``FMDMethod`` with ``motion_prior="forward"`` (a forward-moving camera: driving),
    ``fmd-derotate`` = ``FMDMethod`` with ``derotate=2`` (two passes more on the target turned back by the
    rotation so far),
    ``classic``, ``colmap``, ``trivial`` = ``fmnet.evaluate.TrivialMethod``), an entry point of the
    ``fmd.methods`` group, or ``module:callable`` (``fmnet.evaluate.load_method``: a class is instantiated with no
    arguments, a function is used as it is). Built-in names win over entry points of the same name.

    ``working_size``: ``"auto"`` (``FMD.predict``'s default: inputs of more than ``FMD.working_pixels`` pixels
    are shrunk) or ``"none"`` (the built-in network methods run at the evaluation size: their model's
    ``working_pixels`` is set to None). ``pose_refine``: None (the model's ``default_pose_refine``, ``"tracks"``)
    or ``FMD.predict``'s ``pose_refine`` for the built-in network methods.

    Raises:
        ValueError: an unknown name, a spec that cannot be loaded, or a method that cannot be called as
            ``method(source, targets, K)`` (the message names it), an unknown ``working_size``.
    """
    from fmnet.evaluate import check_method_signature, load_method
    from fmnet.model import FMD

    from fmnet.model import POSE_REFINES

    if working_size not in ("auto", "none"):
        raise ValueError(f"--working-size must be auto or none, got {working_size!r}")
    if pose_refine is not None and pose_refine not in POSE_REFINES:
        raise ValueError(f"--pose-refine must be one of {', '.join(POSE_REFINES)}, got {pose_refine!r}")
    methods: dict[str, Callable] = {}
    for name in names:
        if name in METHOD_FACTORIES:
            methods[name] = METHOD_FACTORIES[name](weights, device, precision)
            model = getattr(methods[name], "model", None)
            if working_size == "none" and isinstance(model, FMD):
                model.working_pixels = None
            if pose_refine is not None and isinstance(model, FMD):
                model.default_pose_refine = pose_refine
            continue
        try:
            methods[name] = load_method(name)
        except ValueError as exc:
            raise ValueError(f"--method(s): {exc} (known: {_known_methods()})") from None
        check_method_signature(methods[name], name)
    return methods


def parse_methods(text: str) -> list[str]:
    """``"fmd,classic,mypkg.mod:my_method"`` -> ``["fmd", "classic", "mypkg.mod:my_method"]``, with a clear error
    for unknown names (built-in, ``fmd.methods`` entry points or ``module:callable``) and repeated ones."""
    from fmnet.evaluate import method_entry_points

    names = [m.strip() for m in str(text).split(",") if m.strip()]
    if not names:
        raise ValueError(f"--method(s): no method given in {text!r} (known: {_known_methods()})")
    eps = method_entry_points()
    unknown = [m for m in names if m not in METHOD_FACTORIES and m not in eps and ":" not in m]
    if unknown:
        raise ValueError(f"--method(s): unknown method {', '.join(map(repr, unknown))} (known: {_known_methods()})")
    repeated = sorted({m for m in names if names.count(m) > 1})
    if repeated:
        raise ValueError(f"--method(s): {', '.join(map(repr, repeated))} given more than once")
    return names


# the loader class of each make_dataset format, for the names of its options (--option KEY=VALUE)
_LOADER_CLASSES = {
    "synthetic": "fmnet.data.synthetic:SyntheticDataset", "teacher": "fmnet.data.teacher:TeacherDataset",
    "gta": "fmnet.data.gta:GTASfMDataset", "demon": "fmnet.data.demon:DeMoNDataset", "tum": "fmnet.data.tum:TUMDataset",
    "7scenes": "fmnet.data.sevenscenes:SevenScenesDataset", "scannet": "fmnet.data.scannet:ScanNetDataset",
    "kitti": "fmnet.data.kitti:KITTIOdometryDataset", "colmap": "fmnet.data.colmap:ColmapDataset",
    "nerf": "fmnet.data.nerf:NerfDataset",
}
_FIXED_OPTIONS = ("self", "path", "num_views", "size")  # given by --data, --views, --size


def dataset_options(format: str) -> list[str] | None:
    """The keyword options the loader of ``format`` takes (its ``__init__`` and, through ``**kw``, its bases'),
    without those fmd sets itself (path, num_views, size); None when they cannot be told (an open ``**kw``)."""
    import importlib
    import inspect

    spec = _LOADER_CLASSES.get(format)
    if spec is None:
        return None
    module, name = spec.split(":")
    cls = getattr(importlib.import_module(module), name)
    names: list[str] = []
    for base in cls.__mro__:
        if "__init__" not in vars(base):
            continue
        params = inspect.signature(vars(base)["__init__"]).parameters.values()
        names += [p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
                  and p.name not in _FIXED_OPTIONS and p.name not in names]
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            return sorted(names)
    return None


def check_dataset_options(format: str, options: dict[str, Any], option: str = "--option") -> None:
    """Refuse an option the loader of ``format`` does not take (before any model loads or data is read).

    Raises:
        ValueError: naming the option and the loader's known options.
    """
    known = dataset_options(format)
    if known is None:
        return
    fixed = [k for k in options if k in _FIXED_OPTIONS]
    if fixed:
        raise ValueError(f"{option} {fixed[0]}=...: set by fmd itself (use --data, --views or --size)")
    bad = [k for k in options if k not in known]
    if bad:
        raise ValueError(f"{option} {bad[0]}: the {format!r} loader has no option {bad[0]!r} (its options: "
                         f"{', '.join(known)})")


def _make_dataset(format: str, path, num_views: int, size, options: dict[str, Any], option: str = "--option"):
    """``make_dataset``, with a keyword it does not take (a TypeError) turned into a ValueError naming it."""
    import re

    from fmnet.data import make_dataset

    try:
        return make_dataset(format, path, num_views=num_views, size=size, **options)
    except TypeError as exc:
        m = re.search(r"unexpected keyword argument '([^']+)'", str(exc))
        if m is None or m[1] not in options:
            raise
        known = dataset_options(format)
        raise ValueError(f"{option} {m[1]}: the {format!r} loader has no option {m[1]!r}"
                         + (f" (its options: {', '.join(known)})" if known else "")) from None


def run_evaluation(args: argparse.Namespace, method_names: list[str], views: list[int],
                   records: list[dict] | None = None) -> dict:
    """Builds the dataset for each number of views and evaluates all methods on the same samples (per-sample
    records appended to ``records`` if given, see ``fmnet.evaluate.evaluate``)."""
    from fmnet.evaluate import evaluate, merge_results
    from fmnet.train.config import parse_size

    size = parse_size(args.size, "--size")
    if args.format != "synthetic":
        if not args.data:
            raise ValueError(f"--data: the {args.format!r} format needs a dataset path")
        if not Path(args.data).exists():
            raise FileNotFoundError(f"--data: dataset not found: {args.data}")
    if args.limit is not None and args.limit < 1:
        raise ValueError(f"--limit must be >= 1, got {args.limit}")
    resamples, boot_seed = getattr(args, "bootstrap", 1000), getattr(args, "bootstrap_seed", 0)
    if resamples < 0:
        raise ValueError(f"--bootstrap must be >= 0, got {resamples}")
    options = parse_options(args.option)
    check_dataset_options(args.format, options)  # before the model loads
    methods = build_methods(method_names, args.weights, args.device, getattr(args, "precision", "fp32"),
                            getattr(args, "working_size", "auto"), getattr(args, "pose_refine", None))
    parts = []
    for v in views:
        dataset = _make_dataset(args.format, args.data, v, size, options)
        if len(dataset) == 0:
            log.warning("%s at %s has no samples with %d views; skipped", args.format, args.data, v)
            continue
        log.info("%d views: %d samples%s", v, len(dataset), f" (first {args.limit})" if args.limit else "")
        parts.append(evaluate(methods, dataset, limit=args.limit, progress=not args.quiet, desc=f"{v} views",
                              resamples=resamples, seed=boot_seed, records=records))
    if not parts:
        raise ValueError(f"no samples to evaluate in {args.data or args.format} for views {views}")
    return merge_results(*parts)


def write_records(path: Path, records: list[dict]) -> None:
    """Writes per-sample records as JSON lines (``fmnet.evaluate.results_from_records`` reads them back)."""
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        for r in records:
            fh.write(json.dumps(r) + "\n")
