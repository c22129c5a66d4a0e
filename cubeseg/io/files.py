"""Small helpers for writing outputs atomically.

Every writer in cubeseg writes into a temporary sibling of its output and
renames it into place only once the whole output is complete, so that a
failure never leaves a half-written file or folder at the output path.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import logging
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_output", "keep_freed_memory", "log_to_file", "sha256_file"]

log = logging.getLogger(__name__)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike[str], *, directory: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; move it to ``path`` on success.

    Parameters
    ----------
    path
        Final output path (file, or folder when ``directory`` is true).
    directory
        Create the temporary path as an empty folder (for Zarr stores and
        image folders) instead of leaving it absent (for files).

    On any exception the temporary path is removed and ``path`` is left as it
    was before (absent, when Snakemake runs the rule). A process killed outright
    (SIGKILL, out of memory) cannot clean up: its temporary sibling
    ``.{name}.*.tmp`` is removed by the next write of the same output (one
    writer per output at a time, as Snakemake guarantees).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
    >>> with atomic_output(out) as tmp:
    ...     _ = tmp.write_text("hello")
    >>> out.read_text()
    'hello'
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    # exactly the names mkdtemp gives below (8 random characters): ".plot1.*.tmp" alone would
    # also match the live ".plot1.zarr.xxxxxxxx.tmp" of a sibling output
    own = re.compile(rf"\.{re.escape(final.name)}\.[a-z0-9_]{{8}}\.tmp")
    for stale in final.parent.glob(f".{glob.escape(final.name)}.*.tmp"):
        if own.fullmatch(stale.name):
            log.info("removing %s, left by a killed earlier run", stale)
            shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    target = tmp if directory else tmp / final.name
    try:
        yield target
        if final.is_dir() and not final.is_symlink():
            shutil.rmtree(final)
        elif final.exists() or final.is_symlink():
            final.unlink()
        os.replace(target, final)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def sha256_file(path: str | os.PathLike[str], chunk_size: int = 1 << 22) -> str:
    """Return the hex SHA-256 of a file, read in chunks of ``chunk_size`` bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_size):
            h.update(block)
    return h.hexdigest()


def log_to_file(path: str | os.PathLike[str]) -> None:
    """Send this process's logging and stderr to ``path`` (a Snakemake rule's ``log:``).

    Used by the thin ``workflow/scripts``: warnings, tracebacks and the library's INFO lines
    all end up in the rule's log file.
    """
    stream = open(path, "w")  # noqa: SIM115 - kept open for the life of the process
    sys.stderr = stream
    logging.basicConfig(
        stream=stream,
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
        force=True,
    )


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the OS.

    For a streaming job process (the ``spherical`` and ``cubemap`` rules): every chunk
    allocates tens of MB of fresh arrays. By default glibc hands blocks above its mmap
    threshold straight back to the kernel when they are freed, so each chunk page-faults
    fresh, zeroed pages again (measured on 20 M points: 60 k minor faults in the spherical
    stage, 26 k with this setting). On a VM that reports free memory to its host, a fresh
    page can cost far more than zeroing it.

    Call it once at the start of a job's process; it changes malloc for the whole process
    (memory stays with the process until it exits), so the library never calls it itself.
    Returns True when both settings were applied (glibc), False elsewhere.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (e.g. musl has no mallopt)
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    ok = mallopt(m_mmap_threshold, int(mmap_threshold)) == 1
    return bool(mallopt(m_trim_threshold, int(trim_threshold)) == 1 and ok)
