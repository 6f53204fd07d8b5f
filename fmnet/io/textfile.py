"""Reading the user's small text files (intrinsics, poses) with a cap on their size.

A path such as ``/dev/zero`` or a multi-gigabyte file given by mistake must give a clear error, not a read until
out of memory: at most ``max_bytes`` are read, and a file with more is refused.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["read_text_file", "MAX_INTRINSICS_BYTES", "MAX_POSES_BYTES"]

MAX_INTRINSICS_BYTES = 4 * 2**20  # an intrinsics file (or a COLMAP cameras.txt under another name): 4 MiB
MAX_POSES_BYTES = 256 * 2**20  # a pose or trajectory file: 256 MiB (about 3 million TUM lines)


def read_text_file(path: str | Path, max_bytes: int, what: str) -> str:
    """The text of ``path``, read only when it holds at most ``max_bytes`` bytes.

    Args:
        path: the file (a regular file, or a pipe / device, of which at most ``max_bytes + 1`` bytes are read).
        max_bytes: the size limit.
        what: what the file is (``"intrinsics file"``), for messages.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a folder, more than ``max_bytes`` bytes, or not UTF-8 text; the message names the file.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{what} {str(path)!r} does not exist")
    if path.is_dir():
        raise ValueError(f"{what} {str(path)!r} is a folder, not a file")
    with open(path, "rb") as fh:
        data = fh.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{what} {str(path)!r} holds more than {max_bytes:,} bytes ({max_bytes / 2**20:.0f} MiB): "
                         "not a file of this kind (a device such as /dev/zero, or the wrong file?)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{what} {str(path)!r} is not a text file") from None
