"""``fmd infer``: depth, flow and relative poses for the user's own images.

A thin wrapper of :func:`fmnet.pipeline.run_pipeline`: this module parses the arguments into a
:class:`fmnet.pipeline.PipelineOptions`, runs the pipeline (which checks every input before the model loads and
writes ``OUT/<source stem>/`` atomically, ``summary.json`` last) and prints one line per source. The pipeline's
``ValueError`` / ``FileNotFoundError`` messages name the option at fault; ``fmnet.cli.main`` prints them as one
line with exit status 2.
"""

from __future__ import annotations

import argparse
import logging

from fmnet.io import parse_size
# the helpers that lived here: imported from fmnet.cli.infer by older code and tests
from fmnet.pipeline import (MIN_IMAGE_SIDE, PipelineOptions, check_camera_plausible, estimate_memory, iter_pipeline,
                            load_model, make_jobs, network_size_for, predict_views, resolve_device,
                            translation_scales)

__all__ = ["add_parser", "run", "options_from_args", "make_jobs", "predict_views", "translation_scales",
           "resolve_device", "network_size_for", "load_model", "check_camera_plausible", "estimate_memory",
           "MIN_IMAGE_SIDE"]

EPILOG = """\
examples:
  # two views, intrinsics as numbers (fx,fy,cx,cy in pixels of the images as they are on disk)
  fmd infer left.png right.png --intrinsics 525,525,319.5,239.5 --out out/

  # a source and three targets, K from a text file (fx fy cx cy, or a 3x3 / 4x4 matrix)
  fmd infer src.jpg t1.jpg t2.jpg t3.jpg --intrinsics K.txt --out out/

  # every image of a folder: the first is the source (or name it with --source)
  fmd infer frames/ --source frame_0010.png --intrinsics K.txt --out out/

  # a video: every frame is a source, its 2 nearest frames the targets; metric depth from a known 0.1 m baseline
  fmd infer frames/ --sequence --neighbours 2 --intrinsics 585,585,320,240 --baseline 0.1 --out out/

  # only some files of a mixed folder (here 7-Scenes colour frames beside their depth maps)
  fmd infer seq-01/ --glob '*.color.png' --sequence --intrinsics 585,585,319.5,239.5 --out out/

  # the default (--poses auto): per target the classic SIFT pipeline's pose where it passes its checks, else a
  # robust solve over SIFT matches and the network's flow, else the network's own; the network then estimates
  # flow and depth along the epipolar lines of those poses. --poses network: the network's own poses (the paper)
  fmd infer src.png t1.png t2.png --intrinsics K.txt --poses network --out out/

  # known poses (odometry, COLMAP...): one 4x4 T_tgt_src per target, as written to poses.txt; depth and poses
  # come out in the units of the file's translations
  fmd infer src.png t1.png --intrinsics K.txt --poses my_poses.txt --out out/

  # camera from a COLMAP model (sparse/0 or a cameras.txt / cameras.bin); its poses too
  fmd infer images/a.jpg images/b.jpg --colmap sparse/0 --out out/ --size 448x320
  fmd infer images/ --sequence --colmap sparse/0 --poses sparse/0 --out out/

output per source (OUT/<source stem>/, at the images' own resolution, written completely or not at all):
depth.npy (float32, 0 = no usable parallax), depth.pfm, depth_div<D>.png (16-bit, depth = v/D), depth_color.png,
flow_<i>_<target>.flo/.png, poses.txt (4x4 T_tgt_src: X_tgt = R X_src + t), poses_tum.txt, colmap/ (camera,
poses, coloured points), points.ply, summary.png, source.png / target_*.png / intrinsics.txt, and summary.json
(written last: validity, parallax, warnings, files).
"""

DESCRIPTION = ("Estimate depth, optical flow and relative poses for your own images with the FMD network: one "
               "source image, one or more target images of the same static scene, and the camera intrinsics.")


def add_parser(subparsers, name: str = "infer", help: str | None = None) -> argparse.ArgumentParser:
    """Register ``fmd infer`` on an argparse subparsers object and set ``func``."""
    p = subparsers.add_parser(name, help=help, description=DESCRIPTION,
                              epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE",
                   help="SOURCE TARGET [TARGET ...], or one folder of images, or (with --sequence) frames")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--intrinsics", metavar="fx,fy,cx,cy|FILE",
                     help="pixels of the images on disk: 4 numbers, or a file with 'fx fy cx cy', a 3x3/4x4 "
                          "matrix, or a COLMAP cameras.txt/.bin")
    cam.add_argument("--colmap", metavar="DIR", help="COLMAP model folder; the camera of the source image is used")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (one sub-folder per source)")
    p.add_argument("--weights", metavar="PATH", help="an FMD.save file, a training checkpoint or a run folder "
                   "(default: the shipped fmnet/weights/fmd_default.pt)")
    p.add_argument("--size", metavar="WxH", type=parse_size,
                   help="network input size (default: about the training resolution, multiples of 32, same aspect)")
    p.add_argument("--device", default=None, metavar="cpu|cuda", help="default: cuda when available, else cpu")
    p.add_argument("--precision", choices=("fp32", "bf16", "auto"), default="auto",
                   help="network precision: auto (default: bf16 where the CPU has AMX or AVX-512 bf16 or the GPU "
                        "has bf16, "
                        "else fp32, logged), fp32, or bf16 (autocast; the geometry stays float32)")
    p.add_argument("--baseline", type=float, metavar="METRES",
                   help="length of the first target's translation: makes depth and poses metric")
    p.add_argument("--poses", metavar="auto|network|classic|FILE|DIR", default="auto",
                   help="where the poses come from: 'auto' (default: per target the best source that passes its "
                        "checks: the classic SIFT pipeline, else one robust solve over SIFT matches and the "
                        "network's flow, else the network's own pose; the source of each is printed and in "
                        "summary.json), 'network' (the network's own poses: the paper's method), 'classic' (the "
                        "SIFT + 8-point pipeline; targets it fails on keep the network's pose), a file of 4x4 "
                        "T_tgt_src matrices, one per target in order (the poses.txt format), or a COLMAP model folder "
                        "(images found by name); metric translations give metric depth")
    p.add_argument("--depth", choices=("fused", "network"), default="fused",
                   help="fused (default): where the poses are not the network's own, the classic plane sweep's depth "
                        "where it is confident and the network's elsewhere, on one scale (summary.json: depth_from); "
                        "network: the depth network's output only")
    p.add_argument("--source", metavar="NAME", help="with a folder: the file name of the source (default: first)")
    p.add_argument("--glob", metavar="PATTERN", help="with a folder: only the images whose name matches, e.g. "
                   "'*.color.jpg'")
    p.add_argument("--sequence", action="store_true",
                   help="every image is a source in turn, its --neighbours nearest frames the targets")
    p.add_argument("--neighbours", type=int, default=None, metavar="K",
                   help="targets per source with --sequence (default: 2)")
    p.add_argument("--motion-prior", choices=("forward",), default=None,
                   help="forward: the camera moves along its optical axis (a car's, a walking person's front camera): "
                        "where the network's own pose is used (--poses network, or auto where no geometric source "
                        "passes) its pose solve starts from forward motion (docs/results.md, 'A motion prior')")
    p.add_argument("--derotate", type=int, default=0, metavar="K",
                   help="where the network's own pose is used: K more passes on the targets turned back by the "
                        "rotation so far, for cameras that turn more than they move (each pass one more network "
                        "run; docs/api.md, 'Rotation-heavy pairs'); default 0 = off")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages, only warnings and errors")
    p.set_defaults(func=run)
    return p


def options_from_args(args: argparse.Namespace) -> PipelineOptions:
    """The :class:`PipelineOptions` of parsed ``fmd infer`` arguments (checked: a bad value raises ValueError)."""
    return PipelineOptions(intrinsics=args.intrinsics, colmap=args.colmap, weights=args.weights, size=args.size,
                           device=args.device, precision=args.precision, baseline=args.baseline, poses=args.poses,
                           depth=args.depth, source=args.source, glob=args.glob, sequence=args.sequence,
                           neighbours=args.neighbours, motion_prior=args.motion_prior, derotate=args.derotate)


def run(args: argparse.Namespace) -> int:
    """Run ``fmd infer`` with parsed arguments; returns the exit code."""
    options = options_from_args(args)
    if options.poses in ("classic", "auto", None):
        logging.getLogger("baselines").setLevel(logging.WARNING)  # its per-target INFO lines would break the bar
    rows, first = [], None  # the table keeps a line per source, not its maps
    for r in iter_pipeline(args.images, out=args.out, options=options, progress=not args.quiet):
        first = first or (r.depth_unit, r.network_size, r.image_size)
        rows.append((r.source.name, len(r.targets), r.median_depth, f"{r.valid_fraction:.0%}",
                     " ".join(f"{a:.1f}" for a in r.rotation_deg), _pose_cell(r), str(r.folder)))
    if not args.quiet:
        _print_table(rows, *first)
    return 0


def _pose_cell(r) -> str:
    """Per target: its pose's source, with the inlier count and confidence where the source has them."""
    cells = []
    for t in r.summary["per_target"]:
        src = str(t.get("pose_source", r.poses_from))
        if t.get("confidence") is not None:
            src += f" ({t.get('inliers', 0)}, {t['confidence']:.2f})"
        if t.get("observable") is False:
            src += " unobservable"
        cells.append(src)
    return " / ".join(cells)


def _print_table(rows, unit: str, size: tuple[int, int], image_size: tuple[int, int] | None = None) -> None:
    at = f" (outputs at the images' {image_size[0]}x{image_size[1]})" if image_size else ""
    print(f"fmd infer: {len(rows)} source(s), network at {size[0]}x{size[1]}{at}; depth in {unit}")
    header = ("source", "targets", "median depth", "valid", "rotation to each target (deg)",
              "pose source (inliers, confidence)", "written to")
    cells = [[r[0], str(r[1]), f"{r[2]:.3g}", r[3], r[4], r[5], r[6]] for r in rows]
    widths = [max(len(header[k]), *(len(c[k]) for c in cells)) for k in range(len(header))]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for c in cells:
        print("  ".join(x.ljust(w) for x, w in zip(c, widths)))
