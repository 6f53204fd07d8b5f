"""The ``fmd`` console entry point: one module per subcommand.

Each subcommand module exposes ``add_parser(subparsers)`` (registers its parser and sets
``func`` to its runner) and is imported lazily so ``fmd --help`` stays fast; ``fmd --version`` is answered before
any subcommand module (or torch) is imported.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from fmnet._version import __version__
from fmnet.extras import MissingExtraError, missing_extra_message

# name -> (module, one-line help)
SUBCOMMANDS = {
    "demo": ("fmnet.cli.demo", "generate a scene, run the shipped weights and the classic baseline, print errors"),
    "infer": ("fmnet.cli.infer", "estimate depth, flow and poses for your own images"),
    "generate": ("fmnet.cli.generate", "render a synthetic SfM dataset with ground truth (GTA-SfM layout)"),
    "train": ("fmnet.cli.train", "train the flow-motion, depth and fusion networks"),
    "eval": ("fmnet.cli.eval", "evaluate a method with the DeMoN protocol on any loader"),
    "compare": ("fmnet.cli.compare", "run fmd, classic and COLMAP on the same samples side by side"),
    "export": ("fmnet.cli.export", "export the network to ONNX for one image size and number of views"),
    "reconstruct": ("fmnet.cli.reconstruct", "a folder of frames -> trajectory, COLMAP model, depth, fused cloud"),
    "eval-trajectory": ("fmnet.cli.eval_trajectory", "ATE (after Sim(3) alignment) and RPE of a TUM trajectory"),
    "view": ("fmnet.cli.view", "look at a reconstruction in a web viewer (viser) or export it as .glb"),
}

__all__ = ["main", "SUBCOMMANDS"]


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fmd",
        description="Flow-Motion and Depth networks: learned monocular stereo and multi-view SfM.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Run 'fmd SUBCOMMAND --help' for the options and examples of each subcommand.",
    )
    parser.add_argument("--version", action="version", version=f"fmd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
            module.add_parser(sub, name=name, help=help_text)  # some import their extra's modules only here
        except ModuleNotFoundError as exc:
            hint = missing_extra_message(exc)
            if hint is None or name in sub.choices:
                raise
            _add_unavailable(sub, name, help_text, hint)  # fails with the install hint when it is run
    return parser


def _add_unavailable(sub, name: str, help_text: str, hint: str) -> None:
    """A subcommand whose optional dependencies are missing: listed, and one line naming the extra when run."""
    # Every argument, options and --help included, goes to ``rest``: with no prefix character ("\0" never starts
    # a command-line argument) nothing is an option to this parser, so 'fmd demo --out DIR' names the extra too
    # (a plain REMAINDER cannot start with an option: argparse said 'unrecognized arguments: --out').
    p = sub.add_parser(name, help=f"{help_text} [needs an extra: {hint.split(': pip install ')[-1]}]",
                       add_help=False, prefix_chars="\0")
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def unavailable(args: argparse.Namespace) -> int:
        raise MissingExtraError(f"fmd {name}: {hint}")

    p.set_defaults(func=unavailable)


def _wants_version(argv: list[str]) -> bool:
    """Whether ``--version`` comes before any subcommand (``fmd --version``)."""
    for token in argv:
        if token == "--version":
            return True
        if not token.startswith("-"):
            return False
    return False


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if _wants_version(argv):  # without building the parser: that imports every subcommand, and torch with them
        print(f"fmd {__version__}")
        return 0
    parser = _build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 1
    level = logging.WARNING if getattr(args, "quiet", False) else logging.INFO
    if getattr(args, "verbose", False):
        level = logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    log = logging.getLogger("fmd")
    try:
        with _sigterm_as_interrupt():  # SIGTERM cleans up as Ctrl-C does (no half-written folder is left)
            rc = args.func(args)
    except KeyboardInterrupt as exc:
        how = "terminated (SIGTERM)" if type(exc).__name__ == "Terminated" else "interrupted (Ctrl-C)"
        log.error("%s; results completed before the interruption are kept, nothing half-written", how)
        return 143 if type(exc).__name__ == "Terminated" else 130
    except ImportError as exc:
        hint = missing_extra_message(exc)
        if hint is None:
            raise
        log.error("%s", hint)
        return 2
    except MemoryError:
        log.error("out of memory; try a smaller --size or fewer targets")
        return 2
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        log.error("%s", _one_line(exc))
        return 2
    except OSError as exc:  # disk full, permission denied, a path that is a file...
        log.error("%s", _one_line(exc))
        return 2
    return int(rc or 0)


def _sigterm_as_interrupt():
    """:func:`fmnet.interrupt.sigterm_as_interrupt`, imported when a subcommand runs."""
    from fmnet.interrupt import sigterm_as_interrupt

    return sigterm_as_interrupt()


def _one_line(exc: BaseException) -> str:
    """The exception as one line (library messages sometimes span several)."""
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.strerror:
        where = f": {exc.filename!r}" if exc.filename else ""
        text = f"{exc.strerror}{where}" + (" (the disk is full)" if exc.errno == 28 else "")
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
