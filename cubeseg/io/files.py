"""Small helpers for writing outputs atomically.

Every writer in cubeseg writes into a temporary sibling of its output and
renames it into place only once the whole output is complete, so that a
failure never leaves a half-written file or folder at the output path.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import hashlib
import io
import logging
import os
import re
import shutil
import sys
import tempfile
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "atomic_output",
    "exit_with_snakemake",
    "is_disk_full",
    "log_to_file",
    "open_output",
    "sha256_file",
    "write_error",
]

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
    was before (absent, when Snakemake runs the rule). An ``OSError`` of the
    writing (a full disk, a read-only folder, an I/O error on the temporary
    path) is raised again as :class:`~cubeseg.errors.OutputWriteError` naming
    ``path`` (:func:`write_error`); other errors pass unchanged. A process killed outright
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
    failed = True
    try:
        try:
            yield target
            if final.is_dir() and not final.is_symlink():
                shutil.rmtree(final)
            elif final.exists() or final.is_symlink():
                final.unlink()
            os.replace(target, final)
            failed = False
        except Exception as exc:
            err = write_error(final, exc, tmp)  # before the clean-up: the free space as it was
            if err is None:
                raise
            raise err from exc
    finally:
        _remove_tree(tmp, settle=failed)


def _remove_tree(path: Path, *, settle: bool = False, tries: int = 12) -> None:
    """Remove the folder ``path``, again while something still writes into it.

    After one write of a writer failed, its other writes in flight (zarr's concurrent chunk
    writes) may go on for a moment: one pass of ``rmtree`` can then leave files, and a chunk
    write can even make the folder anew. With ``settle`` (after a failure) the folder must
    also stay away for 0.1 s."""
    for i in range(tries):
        if path.exists():
            shutil.rmtree(path, ignore_errors=True)
        if not path.exists():
            if not settle:
                return
            time.sleep(0.1)
            if not path.exists():
                return
            continue
        time.sleep(min(0.01 * 2**i, 1.0))  # about 5 s in all
    log.warning("%s could not be removed (something still writes into it); remove it", path)


_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def _chain(exc: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


def is_disk_full(exc: BaseException) -> bool:
    """True when ``exc`` (or an error it was raised from) says that no space is left.

    Looks at ``errno`` (ENOSPC, EDQUOT) and, for libraries that pass only a message
    (Arrow: ``[errno 28] No space left on device``), at the message.
    """
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in _DISK_FULL:
            return True
        text = str(e)
        if any(m in text for m in ("No space left on device", "Disk quota exceeded")) or (
            _is_sqlite(e) and "database or disk is full" in text
        ):
            return True
    return False


def _is_sqlite(exc: BaseException) -> bool:
    """sqlite3's errors (the GeoPackage writer) are no OSError; their message says what failed."""
    return type(exc).__module__ == "sqlite3"


def _size(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError  # pragma: no cover


def _mount_point(path: Path) -> Path:
    d = path.absolute()
    while not d.exists():
        d = d.parent
    while not os.path.ismount(d) and d != d.parent:
        d = d.parent
    return d


def write_error(
    path: str | os.PathLike[str], exc: BaseException, tmp: str | os.PathLike[str] | None = None
) -> OSError | None:
    """The :class:`~cubeseg.errors.OutputWriteError` of a failed write of ``path``, or None.

    A full disk (:func:`is_disk_full`) says so and where (the file system's mount point and
    its free space). Another ``OSError`` becomes a write error when its file lies under
    ``tmp`` (the writer's temporary path) or its errno is EROFS or EFBIG, and so does
    sqlite3's ``disk I/O error`` (the GeoPackage writer); anything else
    (an input that cannot be read, a cubeseg error such as a nested output's
    ``OutputWriteError``) gives None: the caller re-raises it as it is.

    >>> import errno
    >>> e = write_error("/x/out.parquet", OSError(errno.ENOSPC, "No space left on device"))
    >>> e.errno == errno.ENOSPC, str(e).startswith("/x/out.parquet: cannot be written: the disk")
    (True, True)
    """
    from cubeseg.errors import CubesegError, OutputWriteError

    final = Path(path)
    if isinstance(exc, CubesegError):  # said already (a nested output's OutputWriteError)
        return None
    if is_disk_full(exc):
        where = _mount_point(final.parent)
        try:
            usage = shutil.disk_usage(where)
            space = f", {_size(usage.free)} free of {_size(usage.total)}"
        except OSError:
            space = ""
        err = OutputWriteError(
            f"{final}: cannot be written: the disk is full (no space left on the file system "
            f"mounted at {where}{space}). Free space there, or run with the results on a "
            f"larger disk, then rerun; nothing was left at {final}. ({exc})"
        )
        err.errno = errno.ENOSPC
    elif _is_sqlite(exc) and "disk I/O error" in str(exc):
        err = OutputWriteError(
            f"{final}: cannot be written ({exc}). Check that {final.parent} is writable and "
            f"its disk healthy, then rerun; nothing was left at {final}."
        )
        err.errno = errno.EIO
    elif not isinstance(exc, OSError):
        return None
    else:
        name = exc.filename
        under_tmp = False
        if tmp is not None and name is not None:
            try:
                under_tmp = Path(os.fsdecode(name)).absolute().is_relative_to(Path(tmp).absolute())
            except (TypeError, ValueError):
                under_tmp = False
        if not under_tmp and exc.errno not in (errno.EROFS, errno.EFBIG):
            return None
        err = OutputWriteError(
            f"{final}: cannot be written ({exc.strerror or exc}). Check that {final.parent} is "
            f"writable and its disk healthy, then rerun; nothing was left at {final}."
        )
        err.errno = exc.errno
    err.filename = str(final)
    return err


class _RecordingFileIO(io.FileIO):
    """A raw file that remembers the first OSError of a write (see :func:`open_output`)."""

    error: OSError | None = None

    def write(self, b: Any) -> int | None:
        try:
            return super().write(b)
        except OSError as exc:
            if self.error is None:
                self.error = exc
            raise


@contextlib.contextmanager
def open_output(path: str | os.PathLike[str]) -> Iterator[io.BufferedWriter]:
    """Open ``path`` to write bytes (as ``open(path, "wb")``), keeping write errors as they are.

    Some writers call the file's ``write`` from compiled code and replace its ``OSError`` by
    one of their own without the errno (lazrs: ``LazrsError: IoError: Failed to call
    write``), so that a full disk could not be told from a bug. Here the first ``OSError`` of
    a write is raised instead of such an error (chained to it), and :func:`atomic_output`
    then says what happened.
    """
    raw = _RecordingFileIO(path, "w")
    fh = io.BufferedWriter(raw)
    done = False
    try:
        yield fh
        done = True
    except OSError:
        raise
    except Exception as exc:
        if raw.error is not None:
            raise raw.error from exc
        raise
    finally:
        if done:
            fh.close()
        else:
            with contextlib.suppress(OSError):  # the write error is what is raised
                fh.close()


def sha256_file(path: str | os.PathLike[str], chunk_size: int = 1 << 22) -> str:
    """Return the hex SHA-256 of a file, read in chunks of ``chunk_size`` bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_size):
            h.update(block)
    return h.hexdigest()


def _start_time(pid: int) -> str | None:
    """The start time of process ``pid`` (field 22 of /proc/PID/stat), None when it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read().decode("ascii", "replace")
    except OSError:
        return None
    return stat.rsplit(")", 1)[-1].split()[19]  # the fields after the command name, from 3


def _snakemake_ancestor() -> int | None:
    """The nearest ancestor whose command line names snakemake (None: there is none)."""
    pid = os.getppid()
    for _ in range(8):
        if pid <= 1:
            break
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as fh:
                if b"snakemake" in fh.read():
                    return pid
            with open(f"/proc/{pid}/stat", "rb") as fh:
                pid = int(fh.read().decode("ascii", "replace").rsplit(")", 1)[-1].split()[1])
        except (OSError, ValueError, IndexError):
            break
    return None


_WATCHER = """
import os, signal, sys, time
snakemake, started, job, log, interval = sys.argv[1:]
snakemake, job, interval = int(snakemake), int(job), float(interval)
def start_time(pid):
    try:
        with open("/proc/%d/stat" % pid, "rb") as fh:
            return fh.read().decode("ascii", "replace").rsplit(")", 1)[-1].split()[19]
    except OSError:
        return None
def descendants(root):
    parent = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open("/proc/%s/stat" % name, "rb") as fh:
                    parent[int(name)] = int(fh.read().decode("ascii", "replace")
                                            .rsplit(")", 1)[-1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    found, todo = [], [root]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p and c != os.getpid()]
        found += kids
        todo += kids
    return found
while os.getppid() == job:  # the job still runs
    if start_time(snakemake) != started:
        os.kill(job, signal.SIGSTOP)  # no new children meanwhile
        for pid in [job] + descendants(job):  # the job and what it started (3DFin's runner)
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        with open(log, "a") as fh:
            fh.write("the Snakemake process %d that ran this job is gone (killed?): the job "
                     "was stopped without writing its outputs\\n" % snakemake)
        break
    time.sleep(interval)
"""


def exit_with_snakemake(log_path: str | os.PathLike[str], interval_s: float = 0.5) -> bool:
    """Stop this job's process within ``interval_s`` once the Snakemake that started it is gone.

    A Snakemake killed outright (``kill -9``, a lost terminal) cannot stop its jobs; a job
    that went on would write its outputs after Snakemake had recorded them as incomplete,
    beside a rerun of the same job. A small watcher process (a thread could not run while
    a compiled kernel holds the GIL) watches the nearest ``snakemake`` process among this
    one's ancestors, by its start time so that a reused process id is not taken for it,
    and kills this process and the processes it started (SIGKILL) once it is gone, with a
    line in ``log_path``; it ends
    by itself when the job does. The job's outputs, written through
    :func:`atomic_output`, are then absent, and their next write removes the temporary
    files. Linux only (``/proc``); returns False where nothing is watched (no Snakemake
    among the ancestors: also a job whose Snakemake was killed before the job got here,
    in its first second or so; it then runs to its end).
    """
    if not sys.platform.startswith("linux"):
        return False
    pid = _snakemake_ancestor()
    started = None if pid is None else _start_time(pid)
    if pid is None or started is None:
        # no Snakemake above (a job script run by hand, a container with its own process
        # ids, or a Snakemake killed in the job's first second): nothing to watch
        return False
    import subprocess

    try:
        subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", _WATCHER, str(pid), started, str(os.getpid()),
             os.fspath(log_path), str(interval_s)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            close_fds=True,
        )  # fmt: skip
    except OSError:  # no process to be had: the job runs unwatched, as it did before
        return False
    return True


def log_to_file(path: str | os.PathLike[str]) -> None:
    """Send this process's logging and stderr to ``path`` (a Snakemake rule's ``log:``).

    Used by the thin ``workflow/scripts``: warnings, tracebacks and the library's INFO lines
    all end up in the rule's log file. zarr's warning about the ``.snakemake_timestamp``
    marker that Snakemake leaves in directory outputs (the Zarr stores) is silenced in this
    job process only (importing cubeseg changes no warnings filter). Every job calls it
    first, so it also makes the job stop when its Snakemake is killed
    (:func:`exit_with_snakemake`).
    """
    stream = open(path, "w")  # noqa: SIM115 - kept open for the life of the process
    sys.stderr = stream
    warnings.filterwarnings("ignore", message=r"Object at \.snakemake_timestamp is not recognized")
    logging.basicConfig(
        stream=stream,
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(message)s",
        force=True,
    )
    exit_with_snakemake(path)
