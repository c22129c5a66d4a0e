"""Decompress a LAZ file in a separate process, into memory shared with the caller.

Why a process: lazrs (laspy's LAZ engine) holds Python's GIL while it decompresses. Measured
on 2 cores: a Python thread runs at about 5 % of its normal speed while
``laspy.LasReader.chunk_iterator`` decompresses. In one process the spherical stage therefore
alternates between decompressing (both cores) and converting and writing the Parquet (about
one core), and the two never overlap. With the decompression in a worker process they do.

:class:`LazWorker` is the caller's side; running this file (``python -P
.../cubeseg/io/lazworker.py``) is the worker's side. The worker imports only lazrs (the caller
reads the header and passes what the worker needs on its command line), so it is ready in a
few milliseconds.

Protocol (every integer a little-endian int64):

* caller -> worker (stdin): a slot number, once the caller is done with that slot;
* worker -> caller (stdout): ``(slot, n)`` when the slot holds the next ``n`` point
  records; ``(-1, total)`` after the last chunk; ``(-2, k)`` and ``k`` bytes of UTF-8 text
  (the exception) when reading fails.

The shared buffer is an anonymous file (``memfd_create`` on Linux, an unlinked temporary file
elsewhere on POSIX) that the worker inherits as a file descriptor, so nothing is left behind
on disk even when either process is killed. ``slots`` chunks of raw point records fit in it;
while the caller works on one slot the worker decompresses into the others.
"""

from __future__ import annotations

import mmap
import os
import struct
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["available", "LazWorker", "WorkerExited"]

_PAIR = struct.Struct("<qq")
_ONE = struct.Struct("<q")
_END, _ERROR = -1, -2


class WorkerExited(RuntimeError):
    """The worker process ended without reporting an error (killed, out of memory, crashed)."""


def available() -> bool:
    """True where the worker can run: POSIX (file descriptors can be passed to a child)."""
    return os.name == "posix"


def _lazrs_selection(selection: int) -> int:
    """``laspy.DecompressionSelection`` as an int -> lazrs' own bits (they differ)."""
    import laspy
    import lazrs

    sel = laspy.DecompressionSelection(selection)
    bits = 0
    for member in laspy.DecompressionSelection:
        if sel.is_set(member):
            bits |= int(getattr(lazrs, "SELECTIVE_DECOMPRESS_" + member.name))
    return bits


def _shared_file(nbytes: int) -> int:
    """A file descriptor of an anonymous read-write file of ``nbytes`` bytes."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("cubeseg-laz", 0)  # not inheritable until passed explicitly
    else:  # pragma: no cover - macOS and other POSIX systems without memfd
        fd, name = tempfile.mkstemp(prefix="cubeseg-laz-")
        os.unlink(name)
    try:
        os.ftruncate(fd, nbytes)
    except BaseException:
        os.close(fd)
        raise
    return fd


def _read_exact(stream: IO[bytes], n: int) -> bytes:
    data = b""
    while len(data) < n:
        part = stream.read(n - len(data))
        if not part:
            break
        data += part
    return data


class LazWorker:
    """A running worker process that decompresses one LAZ file (see the module docstring).

    The process starts when the object is made, so the caller can do its own set-up while
    the worker starts and decompresses the first chunks. Iterate once over the object
    for the records; :meth:`close` (or the end of the iteration) stops the worker and frees
    the shared memory.

    Parameters
    ----------
    path
        LAS/LAZ file.
    chunk_size
        Points per chunk (the last chunk may be shorter).
    selection
        ``int(laspy.DecompressionSelection)`` of the fields to decompress; the others read 0
        (the shared memory starts zeroed and only the selected fields are ever written).
    slots
        Chunks held in shared memory (>= 2); ``slots - 1`` chunks are decompressed ahead.
    threads
        Decompression threads of the worker (``RAYON_NUM_THREADS``); None keeps the
        environment's setting (lazrs then uses every CPU).
    header
        The file's ``laspy.LasHeader`` when the caller has read it already (it must still
        hold the LasZip VLR, as a header from ``laspy.open`` does before reading points).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        chunk_size: int,
        selection: int,
        slots: int = 3,
        threads: int | None = None,
        header: Any = None,
    ) -> None:
        import laspy

        self.path = Path(path)
        if header is None:
            with laspy.open(self.path) as reader:
                header = reader.header
        self.header = header
        n_points = int(self.header.point_count)
        self.point_size = int(self.header.point_format.size)
        self.chunk_size = max(1, min(int(chunk_size), n_points or 1))
        self.slots = max(2, int(slots))
        self.slot_bytes = self.chunk_size * self.point_size
        zip_vlrs = self.header.vlrs.get("LasZipVlr")
        if not zip_vlrs:
            raise ValueError(f"{self.path}: not LAZ-compressed (no LasZip VLR)")
        facts = [str(self.slots), str(self.chunk_size), str(self.point_size), str(n_points)]
        facts += [str(int(self.header.offset_to_point_data)), str(_lazrs_selection(selection))]
        facts.append(bytes(zip_vlrs[0].record_data).hex())
        env = dict(os.environ)
        if threads is not None:
            env["RAYON_NUM_THREADS"] = str(max(1, int(threads)))
        self._fd = -1
        self._errors: IO[bytes] | None = None
        self._shared: mmap.mmap | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        try:
            self._fd = _shared_file(self.slots * self.slot_bytes)
            self._errors = tempfile.TemporaryFile()
            # -P: the script's folder (cubeseg/) is not put on the module path
            argv = [sys.executable, "-P", str(Path(__file__).resolve()), str(self.path)]
            argv += [str(self._fd), *facts]
            self._shared = mmap.mmap(self._fd, self.slots * self.slot_bytes)
            self._proc = subprocess.Popen(
                argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._errors,
                pass_fds=(self._fd,), env=env, bufsize=0,
            )  # fmt: skip
        except BaseException:
            self.close()
            raise

    def __iter__(self) -> Iterator[Any]:
        """Yield ``laspy.ScaleAwarePointRecord`` chunks in file order.

        A record is a view of the shared memory, valid until the next one is requested: copy
        what you keep.

        Raises
        ------
        RuntimeError
            The worker failed to read the file (the text names its exception).
        WorkerExited
            The worker process ended unexpectedly (killed, out of memory, crashed).
        """
        import laspy

        proc = self._proc
        assert proc is not None and proc.stdin is not None and proc.stdout is not None
        assert self._shared is not None
        fmt, size = self.header.point_format, self.point_size
        view = memoryview(self._shared)
        try:
            while True:
                msg = _read_exact(proc.stdout, _PAIR.size)
                if len(msg) < _PAIR.size:
                    self._exited()
                slot, n = _PAIR.unpack(msg)
                if slot == _END:
                    break
                if slot == _ERROR:
                    raise RuntimeError(_read_exact(proc.stdout, n).decode("utf-8", "replace"))
                start = slot * self.slot_bytes
                packed = laspy.PackedPointRecord.from_buffer(view[start : start + n * size], fmt)
                yield laspy.ScaleAwarePointRecord(
                    packed.array, fmt, self.header.scales, self.header.offsets
                )
                del packed
                try:
                    proc.stdin.write(_ONE.pack(slot))
                except BrokenPipeError:
                    self._exited()
        finally:
            view.release()
            self.close()

    def _exited(self) -> None:
        """Raise :class:`WorkerExited` with the worker's exit code and the end of its stderr."""
        assert self._proc is not None and self._errors is not None
        code = self._proc.wait()
        self._errors.seek(0)
        tail = self._errors.read().decode("utf-8", "replace").strip()[-2000:]
        how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
        raise WorkerExited(
            f"the LAZ decompression worker process {how}" + (f": {tail}" if tail else "")
        )

    def close(self) -> None:
        """Stop the worker (it sees EOF) and free the shared memory; safe to call twice."""
        proc, self._proc = self._proc, None
        if proc is not None:
            for stream in (proc.stdin, proc.stdout):
                try:
                    if stream is not None:
                        stream.close()
                except OSError:
                    pass
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if self._shared is not None:
            try:
                self._shared.close()
                self._shared = None
            except BufferError:  # a caller still holds a record: unmapped when it is freed
                pass
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        if self._errors is not None:
            self._errors.close()


def _worker(argv: list[str]) -> int:
    """The worker's side: decompress the points chunk by chunk straight into the shared slots.

    lazrs (the engine laspy's ``LazrsParallel`` backend drives in the same way) writes into
    the shared memory itself: no intermediate buffer per chunk and no copy.
    """
    import lazrs

    path, fd, slots, chunk_size, size, left, offset, selection = argv[:8]  # see LazWorker
    fd, slots, chunk_size, size = int(fd), int(slots), int(chunk_size), int(size)
    left, offset, vlr = int(left), int(offset), bytes.fromhex(argv[8])
    out = os.fdopen(1, "wb", buffering=0)
    inp = os.fdopen(0, "rb", buffering=0)
    try:
        with open(path, "rb") as fh:
            fh.seek(offset)
            decompressor = lazrs.ParLasZipDecompressor(
                fh, vlr, lazrs.DecompressionSelection(int(selection))
            )
            shared = mmap.mmap(fd, slots * chunk_size * size)
            view = memoryview(shared)
            free = list(range(slots))
            total = 0
            while left > 0:
                if not free:
                    msg = _read_exact(inp, _ONE.size)
                    if len(msg) < _ONE.size:
                        return 0  # the caller stopped early
                    free.append(_ONE.unpack(msg)[0])
                slot = free.pop(0)
                n = min(chunk_size, left)
                start = slot * chunk_size * size
                decompressor.decompress_many(view[start : start + n * size])
                out.write(_PAIR.pack(slot, n))
                total += n
                left -= n
            out.write(_PAIR.pack(_END, total))
    except BrokenPipeError:
        return 0
    except Exception as exc:  # noqa: BLE001 - every failure goes to the caller as text
        text = f"{type(exc).__name__}: {exc}".encode()
        try:
            out.write(_PAIR.pack(_ERROR, len(text)) + text)
        except BrokenPipeError:
            pass
        return 1
    while inp.read(_ONE.size):  # wait until the caller has released every slot
        pass
    return 0


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))
