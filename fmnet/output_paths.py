"""Output paths checked before the work: a command that would fail to write its result fails at once.

``fmd eval --json / --md / --samples``, ``fmd compare --out`` and ``fmd export --onnx`` call these first, so that
a path that is a folder, lies under a file, or is not writable is refused in one line before minutes of work.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["check_output_file", "check_output_dir"]


def _probe(folder: Path, what: str) -> None:
    try:
        fd, name = tempfile.mkstemp(prefix=".fmd-write-test-", dir=folder)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise ValueError(f"{what}: cannot write into {str(folder)!r} ({exc.strerror or exc})") from None


def _make_dir(folder: Path, what: str) -> None:
    for p in (folder, *folder.parents):
        if p.exists() and not p.is_dir():
            raise ValueError(f"{what}: {str(p)!r} is a file, not a folder")
        if p.is_dir():
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"{what}: cannot create the folder {str(folder)!r} ({exc.strerror or exc})") from None


def check_output_file(path: str | os.PathLike, option: str) -> Path:
    """Check that a result file can be written at ``path`` (its folder is created if needed).

    Args:
        path: the file to be written.
        option: the option that named it (``"--json"``), for messages.

    Returns:
        ``path`` as a Path.

    Raises:
        ValueError: ``path`` is a folder (or ends with a separator), a folder on its way is a file, or the folder
            is not writable; one line naming the option and the path.
    """
    text = os.fspath(path)
    path = Path(text)
    what = f"{option} {text!r}"
    if text.endswith(("/", os.sep)) or path.is_dir():
        raise ValueError(f"{what} is a folder; give a file name (e.g. {str(path / 'result')!r} with its suffix)")
    _make_dir(path.parent, what)
    if path.exists():
        if not os.access(path, os.W_OK):
            raise ValueError(f"{what} exists and is not writable")
    else:
        _probe(path.parent, what)
    return path


def check_output_dir(path: str | os.PathLike, option: str) -> Path:
    """Check that result files can be written into the folder ``path`` (created if needed).

    Raises:
        ValueError: ``path`` is a file, a folder on its way is a file, or it is not writable.
    """
    path = Path(path)
    what = f"{option} {str(path)!r}"
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} exists and is not a folder")
    _make_dir(path, what)
    _probe(path, what)
    return path
