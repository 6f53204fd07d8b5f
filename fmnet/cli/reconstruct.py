"""``fmd reconstruct``: a folder of frames -> trajectory, COLMAP model, per-keyframe depth, fused cloud."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

__all__ = ["add_parser", "run", "options_from_args"]

log = logging.getLogger("fmd.reconstruct")

EXAMPLES = """\
examples:
  fmd reconstruct frames/ --intrinsics 525,525,319.5,239.5 --out rec/
  fmd reconstruct ../shared/data/real/7scenes_redkitchen --glob '*.color.jpg' --intrinsics 585,585,320,240 --out rec/
  fmd reconstruct frames/ --intrinsics K.txt --baseline 0.12 --out rec/ && fmd view rec/ --export-glb rec/scene.glb
  fmd eval-trajectory rec/trajectory.txt ../shared/data/real/7scenes_redkitchen
"""


def add_parser(subparsers: argparse._SubParsersAction, name: str = "reconstruct", help: str = "") -> None:
    """Registers ``fmd reconstruct``."""
    from fmnet.reconstruct.fuse import FusionConfig
    from fmnet.reconstruct.keyframes import KeyframeConfig
    from fmnet.reconstruct.options import (DEFAULT_POSES, FUSE_DEPTH_CHOICES, KEYFRAME_FILES, POSE_CHOICES,
                                           ReconstructOptions)
    from fmnet.reconstruct.sweep import SweepConfig

    kf, fu, sw = KeyframeConfig(), FusionConfig(), SweepConfig()
    fuse_default = ReconstructOptions().fuse_depth
    p = subparsers.add_parser(name, help=help, epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
                              description="Keyframes by parallax, the pair poses of the pipeline chained with one "
                              "scale, a pycolmap bundle adjustment over SIFT tracks, the keyframes' depth measured "
                              "again by a plane sweep over their neighbours and fused with a multi-view consistency "
                              "filter. Writes OUT/trajectory.txt (TUM, camera-to-world), "
                              "OUT/colmap/ (COLMAP model), OUT/keyframes/<stem>/ (as fmd infer), OUT/fused.ply, "
                              "OUT/summary.json (frames used and skipped, and why). docs/reconstruct.md.")
    p.add_argument("frames", type=Path, nargs="+", help="a folder of frames (natural order) or the frame files")
    p.add_argument("--out", type=Path, required=True, help="output folder (an earlier reconstruction is replaced)")
    cam = p.add_mutually_exclusive_group(required=True)
    cam.add_argument("--intrinsics", help="fx,fy,cx,cy or a file (as fmd infer) in pixels of the frames on disk")
    cam.add_argument("--colmap", type=Path, help="a COLMAP model folder whose camera is used")
    p.add_argument("--glob", help="only frames whose name matches, e.g. '*.color.jpg'")
    p.add_argument("--poses", choices=POSE_CHOICES, default=DEFAULT_POSES,
                   help=f"pair poses (default {DEFAULT_POSES}: the pipeline's default; classic where it has none)")
    scale = p.add_mutually_exclusive_group()
    scale.add_argument("--baseline", type=float, help="distance between the first two keyframes in metres")
    scale.add_argument("--known-poses", type=Path,
                       help="TUM file of camera-to-world poses of the frames: the result is aligned onto them")
    p.add_argument("--min-parallax", type=float, default=kf.min_parallax,
                   help=f"skip frames whose matches moved less than this fraction of the width (default "
                        f"{kf.min_parallax})")
    p.add_argument("--max-gap", type=int, default=kf.max_gap, help="skip at most this many frames in a row (0: any)")
    p.add_argument("--window", type=int, default=ReconstructOptions().window,
                   help="previous keyframes each keyframe is matched with, while they overlap (default %(default)s)")
    p.add_argument("--no-refine", action="store_true", help="keep the chained poses (no bundle adjustment)")
    p.add_argument("--keyframe-files", choices=KEYFRAME_FILES, default=ReconstructOptions().keyframe_files,
                   help="what each keyframe's folder holds: all (what fmd infer writes) or depth (depth, poses, "
                        "summary.json: about a fifth of the disk) (default %(default)s)")
    p.add_argument("--refine-intrinsics", action="store_true",
                   help="the bundle adjustment also refines the focal lengths and principal point (a camera whose "
                        "intrinsics are not known well)")
    p.add_argument("--fuse-neighbours", type=int, default=fu.neighbours,
                   help=f"keyframes on each side a depth is checked against (default {fu.neighbours})")
    p.add_argument("--fuse-tol", type=float, default=fu.rel_tol,
                   help=f"relative depth agreement of the consistency filter (default {fu.rel_tol})")
    p.add_argument("--fuse-views", type=int, default=fu.min_consistent,
                   help=f"other keyframes that must agree with a fused depth (default {fu.min_consistent})")
    p.add_argument("--fuse-depth", choices=FUSE_DEPTH_CHOICES, default=fuse_default,
                   help=f"depth that is fused (default {fuse_default}): sweep = a plane sweep over the neighbouring "
                        "keyframes with the refined poses; network = the pairs' network depth")
    p.add_argument("--sweep-neighbours", type=int, default=sw.neighbours,
                   help=f"keyframes on each side the plane sweep matches (default {sw.neighbours})")
    p.add_argument("--sweep-planes", type=int, default=sw.num_planes,
                   help=f"planes of the sweep (default {sw.num_planes})")
    p.add_argument("--sweep-size", type=int, default=sw.max_side,
                   help=f"long side in pixels the sweep runs at (default {sw.max_side})")
    p.add_argument("--max-frames", type=int, help="use only the first N frames")
    p.add_argument("--weights", help="network weights (default: the shipped ones)")
    p.add_argument("--size", help="network input size WxH (default: about the training resolution)")
    p.add_argument("--device", help="cpu, cuda, cuda:N (default: CUDA when available)")
    p.add_argument("--precision", default="auto", help="fp32, bf16 or auto (default auto)")
    p.add_argument("--motion-prior", choices=("forward",), default=None,
                   help="forward: a camera moving along its optical axis (driving): the pairs' network passes start "
                        "their pose solve from forward motion (as fmd infer --motion-prior)")
    p.add_argument("--derotate", type=int, default=0, metavar="K",
                   help="where a pair's pose is the network's own: K more passes on the target turned back by the "
                        "rotation so far (as fmd infer --derotate; each pass one more network run); default 0 = off")
    p.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    p.set_defaults(func=run)


def options_from_args(args: argparse.Namespace):
    """The :class:`fmnet.reconstruct.ReconstructOptions` of the parsed command line."""
    from fmnet.reconstruct import FusionConfig, KeyframeConfig, ReconstructOptions, SweepConfig

    return ReconstructOptions(
        intrinsics=args.intrinsics, colmap=args.colmap, glob=args.glob, weights=args.weights, size=args.size,
        device=args.device, precision=args.precision, poses=args.poses, baseline=args.baseline,
        known_poses=args.known_poses, keyframes=KeyframeConfig(min_parallax=args.min_parallax, max_gap=args.max_gap),
        window=args.window, refine=not args.no_refine, refine_intrinsics=args.refine_intrinsics,
        keyframe_files=args.keyframe_files,
        fusion=FusionConfig(neighbours=args.fuse_neighbours, rel_tol=args.fuse_tol, min_consistent=args.fuse_views),
        fuse_depth=args.fuse_depth,
        sweep=SweepConfig(neighbours=args.sweep_neighbours, num_planes=args.sweep_planes, max_side=args.sweep_size),
        max_frames=args.max_frames, motion_prior=args.motion_prior, derotate=args.derotate)


def run(args: argparse.Namespace) -> int:
    """Runs ``fmd reconstruct``; prints one line of figures."""
    from fmnet.reconstruct import reconstruct

    frames = args.frames[0] if len(args.frames) == 1 and args.frames[0].is_dir() else args.frames
    r = reconstruct(frames, out=args.out, options=options_from_args(args), progress=not args.quiet)
    s = r.summary
    print(f"{s['num_keyframes']} keyframes, {s['num_skipped']} frames skipped of {s['num_frames']}; "
          f"mean reprojection error {r.mean_reprojection_error:.3f} px "
          f"({s['refinement']['num_points']} points); {len(r.points)} fused points; "
          f"{s['timing_s']['per_frame']:.2f} s per frame -> {args.out}")
    return 0
