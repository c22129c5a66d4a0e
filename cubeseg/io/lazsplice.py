"""The labelled LAZ of a LAZ 1.4 source without compressing its unchanged fields again.

A labelled copy (:func:`cubeseg.io.lasout.write_labeled_las`) keeps every field of every
source record and changes only the class of each point (with ``las_classes``) and the new
extra bytes appended to it. Decompressing the whole source and compressing the whole copy
again costs about as much as ``laspy`` reading and writing the file.

LAZ 1.4 point formats 6-8 are compressed in *layers* (LASzip's "layered chunked"
compressor, the ``POINT14``, ``RGB14``, ``RGBNIR14`` and ``BYTE14`` items of version 3):
each chunk of points holds its first point raw, then the points' count and the byte size
of every layer, then the layers, each one arithmetic-coded stream of its own. A layer's
stream depends only on its own field, on the scanner channel (which selects the models)
and, for the classification, on the points' return number and number of returns. So:

* the layers of fields the copy keeps (X/Y with the returns and the channel, Z, the flags,
  intensity, scan angle, user data, point source, GPS time, RGB, NIR, the source's extra
  bytes) are copied byte for byte from the source's chunks;
* the classification layer and one layer per new extra byte come from compressing, with
  lazrs and the same chunk size, *stand-in* records that hold the copy's returns, scanner
  channel, classification and new extra bytes (every other field 0): lazrs codes these
  layers exactly as in the copy, since nothing else enters them;
* only the returns, the scanner channel, Z (for the header's bounds) and, with
  ``las_classes``, the classification are decompressed from the source (lazrs' selective
  decompression).

At 21.7 M points the labelled LAZ took 5.1-5.4 s (8.9-9.3 s CPU) to write instead of
11.0-11.3 s (18.8-19.2 s CPU) (``benchmarks/bench_reproject.py --steps``,
docs/performance.md).

The copy keeps the source's chunk size; where that is lazrs' default (50,000 points, what
laspy writes) the file is byte for byte the one laspy writes with lazrs, header, VLRs, chunk
table and EVLRs included (``tests/test_lazsplice.py`` compares them; with another chunk size
the points, header fields and VLRs are the same). Sources
of other kinds (LAS, LAZ of point formats 0-5, waveform formats 9 and 10, variable-size
chunks such as COPC's, items of other versions) return ``None`` from :func:`plan` and
the caller re-encodes every field with laspy. A chunk that does not parse as its chunk table says
raises :class:`Unspliceable` before anything of it is written.
"""

from __future__ import annotations

import copy
import io
import struct
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import laspy
import lazrs
import numpy as np
from laspy.vlrs.known import LasZipVlr

from cubeseg import kernels

__all__ = ["Plan", "Unspliceable", "plan", "write"]

_LASZIP = ("laszip encoded", 22204)
_LAYERED = 3  # LASzip's compressor id of layered chunked compression (point formats 6-10)
_VARIABLE = 0xFFFFFFFF  # chunk size of variable-size chunks
_POINT14, _RGB14, _RGBNIR14, _BYTE14 = 10, 11, 12, 14
_POINT14_SIZE = 30
#: layers of each item (BYTE14: one per byte); POINT14's third layer is the classification
_LAYERS = {_POINT14: 9, _RGB14: 1, _RGBNIR14: 2}
_CLASS_LAYER = 2
_BITFIELDS, _FLAGS, _CLASS = 14, 15, 16  # byte offsets in a point format 6-10 record
_CHANNEL_BITS = 0x30
#: points decompressed, recoded and written at a time (a whole number of chunks)
_BLOCK_POINTS = 1 << 20


class Unspliceable(RuntimeError):
    """The source's chunks are not what its LASzip VLR and chunk table say."""


@dataclass(frozen=True)
class Plan:
    """How a source's chunks become the copy's (see :func:`plan`)."""

    chunk_size: int
    source_vlr: bytes
    out_vlr: bytes
    stand_in_vlr: bytes
    colour_layers: int  # layers of the RGB14 / RGBNIR14 item, 0 without one
    source_bytes: int  # extra bytes of the source
    new_bytes: int  # extra bytes the copy appends


def _items(data: bytes) -> tuple[int, int, list[tuple[int, int, int]]]:
    """(compressor, chunk size, items as (type, size, version)) of a LASzip VLR's data."""
    compressor = struct.unpack_from("<H", data, 0)[0]
    chunk_size = struct.unpack_from("<I", data, 12)[0]
    n_items = struct.unpack_from("<H", data, 32)[0]
    if len(data) < 34 + 6 * n_items:
        raise ValueError("LASzip VLR shorter than its item list")
    return (
        compressor,
        chunk_size,
        [struct.unpack_from("<HHH", data, 34 + 6 * i) for i in range(n_items)],
    )


def _with_chunk_size(data: bytes, chunk_size: int) -> bytes:
    return data[:12] + struct.pack("<I", chunk_size) + data[16:]


def _layout(items: list[tuple[int, int, int]]) -> tuple[int, int] | None:
    """(colour layers, extra bytes) of a POINT14 [RGB14 | RGBNIR14] [BYTE14] item list, all
    of version 3; None for any other list."""
    if not items or items[0] != (_POINT14, _POINT14_SIZE, 3):
        return None
    rest = items[1:]
    colour = 0
    if rest and rest[0][0] in (_RGB14, _RGBNIR14):
        if rest[0][2] != 3:
            return None
        colour = _LAYERS[rest[0][0]]
        rest = rest[1:]
    extra = 0
    if rest and rest[0][0] == _BYTE14:
        if rest[0][2] != 3:
            return None
        extra = rest[0][1]
        rest = rest[1:]
    return None if rest else (colour, extra)


def plan(source: laspy.LasHeader, out: laspy.LasHeader) -> Plan | None:
    """How to splice the copy with header ``out`` from the source with header ``source``,
    or None where the source is not a LAZ 1.4 file of layered, fixed-size chunks of point
    format 6, 7 or 8 whose records are the first bytes of the copy's."""
    vlrs = [v for v in source.vlrs if (getattr(v, "user_id", ""), v.record_id) == _LASZIP]
    if len(vlrs) != 1 or source.point_format.id not in (6, 7, 8) or source.point_count == 0:
        return None
    if out.point_format.id != source.point_format.id:
        return None
    data = bytes(vlrs[0].record_data)
    try:
        compressor, chunk_size, items = _items(data)
    except (ValueError, struct.error):
        return None
    layout = _layout(items)
    if compressor != _LAYERED or chunk_size in (0, _VARIABLE) or layout is None:
        return None
    colour, source_bytes = layout
    if source_bytes != source.point_format.num_extra_bytes:
        return None
    new_bytes = out.point_format.num_extra_bytes - source_bytes
    if new_bytes <= 0 or out.point_format.size != source.point_format.size + new_bytes:
        return None
    fmt = out.point_format.id
    out_vlr = _with_chunk_size(
        lazrs.LazVlr.new_for_compression(fmt, out.point_format.num_extra_bytes).record_data(),
        chunk_size,
    )
    out_layout = _layout(_items(out_vlr)[2])
    if out_layout != (colour, source_bytes + new_bytes):
        return None
    stand_in = _with_chunk_size(
        lazrs.LazVlr.new_for_compression(6, new_bytes).record_data(), chunk_size
    )
    return Plan(chunk_size, data, out_vlr, stand_in, colour, source_bytes, new_bytes)


def _chunk_parts(
    buf: memoryview, record: int, n_layers: int, points: int, where: str, size: int | None = None
) -> tuple[memoryview, bytes, list[memoryview], int]:
    """(raw first point, count bytes, layers, byte size) of the compressed chunk at the start
    of ``buf``: of ``size`` bytes (the chunk table's), or as many as its layers take."""
    head = record + 4 + 4 * n_layers
    if len(buf) < head:
        raise Unspliceable(f"{where}: {len(buf)} bytes, fewer than its first point and sizes")
    count = struct.unpack_from("<I", buf, record)[0]
    if count != points:
        raise Unspliceable(f"{where}: holds {count} points, the chunk table says {points}")
    sizes = struct.unpack_from(f"<{n_layers}I", buf, record + 4)
    if size is not None and head + sum(sizes) != size:
        raise Unspliceable(
            f"{where}: its layers take {head + sum(sizes)} bytes, the chunk table says {size}"
        )
    if head + sum(sizes) > len(buf):
        raise Unspliceable(f"{where}: its layers take more bytes than there are")
    layers, pos = [], head
    for s in sizes:
        layers.append(buf[pos : pos + s])
        pos += s
    return buf[:record], bytes(buf[record : record + 4]), layers, pos


def _grow(hdr: laspy.LasHeader, stats: np.ndarray, m: int) -> None:
    """What ``laspy.LasHeader.grow`` counts of ``m`` points with these
    :func:`cubeseg.kernels.record_stats`: the point count, the bounds (each computed as laspy
    does) and the points by return; not the Extra Bytes statistics (the caller writes exact
    ones) nor the GPS time range (no LAS header field)."""
    for i in range(3):
        lo, hi = np.int32(stats[2 * i]), np.int32(stats[2 * i + 1])
        hdr.maxs[i] = max(hdr.maxs[i], hi * hdr.scales[i] + hdr.offsets[i])
        hdr.mins[i] = min(hdr.mins[i], lo * hdr.scales[i] + hdr.offsets[i])
    hdr.number_of_points_by_return[:15] += stats[7:22].astype(np.uint64)
    hdr.point_count += m


def _stand_in_chunks(stand_in: np.ndarray, vlr: lazrs.LazVlr, chunk_size: int) -> bytes:
    """lazrs' compressed chunks of the stand-in records (without the offset and table)."""
    buf = io.BytesIO()
    compressor = lazrs.ParLasZipCompressor(buf, vlr)
    compressor.compress_many(stand_in.reshape(-1))
    compressor.done()
    data = buf.getvalue()
    (table_at,) = struct.unpack_from("<q", data, 0)
    return data[8:table_at]


def write(
    fh: IO[bytes],
    src: Path,
    source: laspy.LasHeader,
    out: laspy.LasHeader,
    the_plan: Plan,
    cols: dict[str, np.ndarray],
    codes: np.ndarray | None,
    source_classification: str | None,
) -> tuple[laspy.LasHeader, tuple[int, int] | None]:
    """Write the copy's header, VLRs and point data (with the chunk table) to ``fh``.

    ``cols``: the new dimensions' values (name -> (N,) array, ``out``'s extra dimensions
    after the source's, in order, except ``source_classification``); ``codes``: the new
    classes (None keeps the source's; then ``source_classification`` is None too, else the
    name of the dimension that gets the source's classes). Returns the header written, with
    the points' count, bounds and returns counted (the caller writes the EVLRs and then
    the header again, with its Extra Bytes statistics), and the (min, max) of the source's
    classes where ``codes`` is given."""
    p = the_plan
    n = int(source.point_count)
    cs = p.chunk_size
    n_chunks = -(-n // cs)
    src_fmt, out_fmt = source.point_format, out.point_format
    src_size = src_fmt.size
    src_layers = _LAYERS[_POINT14] + p.colour_layers + p.source_bytes
    stand_layers = _LAYERS[_POINT14] + p.new_bytes
    stand_size = _POINT14_SIZE + p.new_bytes

    hdr, table_offset_at = _start(fh, out, p)
    table: list[tuple[int, int]] = []
    kept_lo, kept_hi = 255, -1

    selection = lazrs.SELECTIVE_DECOMPRESS_XY_RETURNS_CHANNEL | lazrs.SELECTIVE_DECOMPRESS_Z
    if codes is not None:
        selection |= lazrs.SELECTIVE_DECOMPRESS_CLASSIFICATION
    stand_vlr = lazrs.LazVlr(p.stand_in_vlr)
    per_block = max(1, _BLOCK_POINTS // cs) * cs
    decoded = np.zeros(min(per_block, n) * src_size, dtype=np.uint8)
    stand_in = np.zeros((min(per_block, n), stand_size), dtype=np.uint8)
    # where each new dimension's bytes go in a stand-in record
    new_at = {
        name: _POINT14_SIZE + off - src_size
        for name, (_, off, *_) in (out_fmt.dtype().fields or {}).items()
        if off >= src_size
    }
    with (
        open(src, "rb") as raw,
        open(src, "rb") as for_lazrs,
        ThreadPoolExecutor(1, thread_name_prefix="cubeseg-laz-write") as writer,
    ):
        raw.seek(source.offset_to_point_data)
        src_vlr = lazrs.LazVlr(p.source_vlr)
        src_table = lazrs.read_chunk_table(raw, src_vlr)
        if src_table is None or len(src_table) != n_chunks:
            raise Unspliceable(
                f"{src}: its chunk table lists {0 if src_table is None else len(src_table)} "
                f"chunks; {n} points in chunks of {cs} make {n_chunks}"
            )
        for_lazrs.seek(source.offset_to_point_data)
        decompressor = lazrs.ParLasZipDecompressor(
            for_lazrs, p.source_vlr, lazrs.DecompressionSelection(selection)
        )
        raw.seek(source.offset_to_point_data + 8)
        pending: list[Future[Any]] = []  # the file is written on a thread, a block behind
        for c0 in range(0, n_chunks, per_block // cs):
            c1 = min(c0 + per_block // cs, n_chunks)
            p0, p1 = c0 * cs, min(c1 * cs, n)
            m = p1 - p0
            dec = decoded[: m * src_size].reshape(m, src_size)
            decompressor.decompress_many(dec.reshape(-1))
            stats = kernels.record_stats(dec)
            _grow(hdr, stats, m)
            sb = stand_in[:m]
            columns = [(_BITFIELDS, dec, _BITFIELDS, 1, 0xFF),
                       (_FLAGS, dec, _FLAGS, 1, _CHANNEL_BITS)]  # fmt: skip
            for name, arr in cols.items():
                values = np.ascontiguousarray(arr[p0:p1])
                columns.append((new_at[name], values, 0, values.dtype.itemsize, 0xFF))
            if codes is not None:
                assert source_classification is not None
                kept_lo, kept_hi = min(kept_lo, int(stats[22])), max(kept_hi, int(stats[23]))
                columns.append((new_at[source_classification], dec, _CLASS, 1, 0xFF))
                columns.append((_CLASS, codes[p0:p1], 0, 1, 0xFF))
            kernels.copy_columns(sb, columns)
            coded = memoryview(_stand_in_chunks(sb, stand_vlr, cs))
            block = memoryview(raw.read(sum(b for _, b in src_table[c0:c1])))
            parts = _splice_block(
                src, block, coded, src_table, range(c0, c1), (n, cs, p0), sb,
                (src_size, src_layers, stand_size, stand_layers), codes is not None, table,
            )  # fmt: skip
            for f in pending:  # at most one block waits to be written
                f.result()
            pending = [writer.submit(fh.write, b"".join(parts))]
        for f in pending:
            f.result()
    _write_table(fh, table, p, table_offset_at)
    return hdr, ((kept_lo, kept_hi) if codes is not None and kept_hi >= 0 else None)


def _splice_block(
    src: Path,
    block: memoryview,
    coded: memoryview,
    src_table: Any,
    chunks: range,
    at_points: tuple[int, int, int],
    sb: np.ndarray,
    layout: tuple[int, Any, int, Any],
    with_codes: bool,
    table: list[tuple[int, int]],
) -> list[Any]:
    """The output chunks of one block of source chunks (``chunks``), spliced from the
    source's compressed bytes ``block`` and the stand-in's ``coded`` ones; appends each
    chunk's (points, bytes) to ``table``. ``at_points``: the scan's points, the chunk size
    and the block's first point; ``sb``: the block's stand-in records; ``layout``: the
    source's record size and layers, the stand-in's record size and layers."""
    n, cs, p0 = at_points
    src_size, src_layers, stand_size, stand_layers = layout
    parts: list[Any] = []
    at = at_stand = 0
    for c in chunks:
        points = min(cs, n - c * cs)
        size = src_table[c][1]
        where = f"{src}: chunk {c}"
        first, count, layers, _ = _chunk_parts(
            block[at:], src_size, src_layers, points, where, size
        )
        at += size
        _, _, stand_parts, stand_len = _chunk_parts(
            coded[at_stand:], stand_size, stand_layers, points, f"{where} (stand-in)"
        )
        at_stand += stand_len
        # the first point raw: the source's record (its new class), then the new bytes
        row = bytearray(first)
        if with_codes:
            row[_CLASS] = sb[c * cs - p0, _CLASS]
            layers[_CLASS_LAYER] = stand_parts[_CLASS_LAYER]
        row += sb[c * cs - p0, _POINT14_SIZE:].tobytes()
        layers += stand_parts[_LAYERS[_POINT14] :]
        chunk = [row, count, struct.pack(f"<{len(layers)}I", *map(len, layers)), *layers]
        parts += chunk
        table.append((points, sum(map(len, chunk))))
    if at != len(block) or at_stand != len(coded):
        raise Unspliceable(
            f"{src}: chunks {chunks.start}-{chunks.stop - 1} do not add up to their bytes"
        )
    return parts


def _start(fh: IO[bytes], out: laspy.LasHeader, p: Plan) -> tuple[laspy.LasHeader, int]:
    """Write the copy's header (``out`` with the plan's LAZ VLR, counts reset) and a place
    for the chunk table's offset; the header and where that offset goes."""
    hdr = copy.deepcopy(out)
    for v in [v for v in hdr.vlrs if isinstance(v, LasZipVlr)]:
        hdr.vlrs.remove(v)
    hdr.partial_reset()
    hdr.are_points_compressed = True
    hdr.vlrs.append(LasZipVlr(p.out_vlr))
    hdr.write_to(fh)
    table_offset_at = fh.tell()
    fh.write(struct.pack("<q", -1))
    return hdr, table_offset_at


def _write_table(
    fh: IO[bytes], table: list[tuple[int, int]], p: Plan, table_offset_at: int
) -> None:
    """Write the chunk table after the points and its offset where :func:`_start` left room."""
    table_at = fh.tell()
    lazrs.write_chunk_table(fh, table, lazrs.LazVlr(p.out_vlr))
    end = fh.tell()
    fh.seek(table_offset_at)
    fh.write(struct.pack("<q", table_at))
    fh.seek(end)
