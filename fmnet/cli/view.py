"""``fmd view OUT``: the cameras, trajectory and fused cloud of ``fmd reconstruct`` in a web viewer, or a .glb."""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

__all__ = ["add_parser", "run"]

log = logging.getLogger("fmd.view")

EXAMPLES = """\
examples:
  fmd view rec/                          # http://127.0.0.1:8080 in a browser; Ctrl-C ends it
  fmd view rec/ --export-glb rec/scene.glb   # one file for any 3D viewer (Blender, MeshLab, three.js)
"""


def add_parser(subparsers: argparse._SubParsersAction, name: str = "view", help: str = "") -> None:
    """Registers ``fmd view``."""
    p = subparsers.add_parser(name, help=help, epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
                              description="Show a reconstruction (fmd reconstruct's OUT): the keyframes' cameras, the "
                              "trajectory and fused.ply (or the COLMAP points) in viser's web viewer, served from "
                              "this machine; or write them as one .glb scene (trimesh). Needs the 'viewer' extra.")
    p.add_argument("out", type=Path, help="the folder fmd reconstruct wrote")
    p.add_argument("--export-glb", type=Path, help="write the scene as a .glb file (and do not start the viewer)")
    p.add_argument("--serve", action="store_true", help="start the viewer also with --export-glb")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    p.add_argument("--max-points", type=int, default=500_000, help="show at most this many cloud points")
    p.add_argument("--quiet", action="store_true", help="warnings only")
    p.set_defaults(func=run)


def _need(module: str, what: str) -> None:
    """Fail with the install hint of the ``viewer`` extra when ``module`` is missing."""
    import importlib.util

    from fmnet.extras import DISTRIBUTION, MissingExtraError

    if importlib.util.find_spec(module) is None:
        raise MissingExtraError(f"fmd view: {what} needs {module}, which is not installed: "
                                f"pip install '{DISTRIBUTION}[viewer]'", name=module)


def run(args: argparse.Namespace) -> int:
    """Runs ``fmd view``."""
    from fmnet.reconstruct.view import export_glb, load_scene, serve

    scene = load_scene(args.out, max_points=args.max_points)
    if args.export_glb is not None:
        _need("trimesh", "--export-glb")
        path = export_glb(scene, args.export_glb)
        print(f"wrote {path} ({len(scene.cam2world)} cameras, {len(scene.points)} points from {scene.cloud})")
        if not args.serve:
            return 0
    _need("viser", "the web viewer")
    server = serve(scene, host=args.host, port=args.port)
    print(f"viewer at http://{args.host}:{server.get_port()} - Ctrl-C ends it", flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        server.stop()
