"""PCD v0.7 point clouds: read and write ``ascii``, ``binary`` and ``binary_compressed``.

The V2X-Seq-SPD point clouds are PCD files with fields ``x y z intensity``
(docs/V2X_SEQ_SPD_FORMAT.md section 6). This module reads any field order, extra fields and the
types the PCD format defines (``F`` of size 4 or 8, ``U``/``I`` of size 1, 2, 4 or 8), and
drops rows holding NaN. It writes ``x y z intensity`` as ``F`` size 4 (float32), intensity on
the 0-255 scale of the real dataset, as PCL, Open3D and pypcd4 read them.

LZF (the ``binary_compressed`` codec) is implemented here in NumPy and plain Python so
that the library needs no compiled extension. Reading uses the C decoder of the ``lzf``
module (python-neo-lzf, installed with pypcd4) when it is present: its output is the same
bytes, about 30x sooner for a 20k-point cloud; a stream it refuses is decoded again here, so
that the error says what is wrong. ``binary_compressed`` stores the fields
column-wise (every x, then every y, ...), LZF-compresses that block and writes
``compressed_size uncompressed_size`` (two little-endian uint32) before it.

Nothing is allocated from a size the file states before that size is checked against the
file: ``uncompressed_size`` must equal POINTS x the record size (what PCL, pypcd4 and
:func:`write_pcd` write), LZF expands at most :data:`LZF_MAX_RATIO` = 88 times (a 3-byte back
reference yields 264 bytes), and no cloud decodes to more than :data:`MAX_DECODED_BYTES` (1 GiB,
67 M points of 16 bytes; a LiDAR sweep of the dataset holds about 10^5 points). POINTS must
equal WIDTH x HEIGHT, and a field that is read (x, y, z, intensity) may appear once.
"""
from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

try:                                    # the optional C decoder (same output; see the module docstring)
    from lzf import decompress as _c_lzf_decompress
except ImportError:                     # pragma: no cover - pypcd4 brings it
    _c_lzf_decompress = None

ENCODINGS = ("ascii", "binary", "binary_compressed")
_TYPES = {("F", 4): "<f4", ("F", 8): "<f8",
          ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
          ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}

# LZF limits (liblzf): literal runs of 1..32 bytes, back references of 3..264 bytes
# reaching at most 8192 bytes back.
_MAX_LIT = 32
_MAX_OFF = 1 << 13
_MAX_REF = (1 << 8) + (1 << 3)
LZF_MAX_RATIO = (_MAX_REF + 1) // 3    # 88: the most bytes one compressed byte decodes to
MAX_DECODED_BYTES = 1 << 30            # the largest binary_compressed block read (see the module docstring)
_READ_FIELDS = ("x", "y", "z", "intensity")


# --------------------------------------------------------------------------- LZF
def lzf_decompress(data: bytes, expected_size: int | None = None) -> bytes:
    """Decode an LZF stream (liblzf format).

    Literal runs and non-overlapping back references are copied with slices; an
    overlapping back reference (distance < length) repeats its period.

    Args:
        data: the compressed bytes.
        expected_size: if given, the decoded length must equal it.
    Returns:
        The decoded bytes.
    Raises:
        ValueError: on a corrupt stream or a length other than ``expected_size``.
    """
    data = bytes(data)
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            end = i + ctrl + 1
            if end > n:
                raise ValueError(f"LZF stream: literal run of {ctrl + 1} bytes passes the end of the input")
            out += data[i:end]
            i = end
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise ValueError("LZF stream: back reference cut off after its control byte")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError("LZF stream: back reference cut off before its offset byte")
        dist = ((ctrl & 0x1F) << 8) + data[i] + 1
        i += 1
        length += 2
        start = len(out) - dist
        if start < 0:
            raise ValueError(f"LZF stream: back reference {dist} bytes before the start of the output")
        if dist >= length:
            out += out[start:start + length]
        else:  # overlapping copy: the output repeats with period dist
            out += (out[start:] * (length // dist + 1))[:length]
    if expected_size is not None and len(out) != expected_size:
        raise ValueError(f"LZF stream decodes to {len(out)} bytes, expected {expected_size}")
    return bytes(out)


def _fast_lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """:func:`lzf_decompress` through the C decoder when present; a stream it refuses is decoded
    by :func:`lzf_decompress`, which raises the ValueError that names the fault."""
    if _c_lzf_decompress is not None:
        try:
            out = _c_lzf_decompress(bytes(data), expected_size)
        except ValueError:
            out = None
        if out is not None and len(out) == expected_size:
            return out
    return lzf_decompress(data, expected_size)


def _match_candidates(buf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions whose next 3 bytes occurred at most 8192 bytes earlier, and that earlier place.

    The nearest previous position holding the same 3-byte key comes out of one sort of
    ``key * 2^k + position``.

    Args:
        buf: (n,) uint8 input.
    Returns:
        (pos, ref): (m,) int64 ascending positions and the position each one repeats.
    """
    n = buf.size
    if n < 3:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    b = buf.astype(np.int64)
    key = (b[:-2] << 16) | (b[1:-1] << 8) | b[2:]  # (n - 2,) 24-bit keys
    shift = int(n).bit_length()
    packed = np.sort((key << shift) | np.arange(n - 2))  # grouped by key, then by position
    at = packed & ((1 << shift) - 1)
    same = (packed[1:] >> shift) == (packed[:-1] >> shift)
    prev = np.full(n - 2, -1, dtype=np.int64)
    prev[at[1:][same]] = at[:-1][same]
    pos = np.flatnonzero((prev >= 0) & (np.arange(n - 2) - prev <= _MAX_OFF))
    return pos, prev[pos]


def _common_prefix(buf: np.ndarray, pos: np.ndarray, ref: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """Exact common-prefix length of ``buf[pos:]`` and ``buf[ref:]``, at most ``cap``.

    Compares 8 bytes at a time (little-endian uint64 words), then finds the first
    differing byte of the last word.
    """
    n = buf.size
    padded = np.concatenate([buf, np.zeros(8, np.uint8)])
    words = np.lib.stride_tricks.sliding_window_view(padded, 8)[:n].copy().view("<u8")[:, 0]  # (n,)
    length = np.zeros(pos.size, dtype=np.int64)
    active = np.arange(pos.size)
    while active.size:
        a, b = words[pos[active] + length[active]], words[ref[active] + length[active]]
        equal = a == b
        diff = (a[~equal] ^ b[~equal]).view(np.uint8).reshape(-1, 8)
        length[active[~equal]] += (diff != 0).argmax(axis=1)  # leading equal bytes of the word
        length[active[equal]] += 8
        active = active[equal]
        active = active[length[active] < cap[active]]
    return np.minimum(length, cap)


def _match_lengths(buf: np.ndarray, pos: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Match length (3..264, and not past the end) of every candidate.

    Candidates at consecutive positions with the same distance form a chain whose
    matches all end where the last one's does, so only each chain's last member is
    compared byte by byte: ``L(p) = min(cap(p), p_last - p + L(p_last))``. This keeps
    long runs (zeros, repeated values) as cheap as random data.

    Returns:
        (m,) int64 lengths.
    """
    m = pos.size
    cap = np.minimum(_MAX_REF, buf.size - pos)
    if m == 0:
        return cap
    dist = pos - ref
    new_chain = np.ones(m, dtype=bool)
    new_chain[1:] = (pos[1:] != pos[:-1] + 1) | (dist[1:] != dist[:-1])
    chain = np.cumsum(new_chain) - 1  # (m,) chain index of each candidate
    last = np.flatnonzero(np.append(new_chain[1:], True))  # last member of each chain
    tail = _common_prefix(buf, pos[last], ref[last], cap[last])
    return np.minimum(cap, pos[last][chain] - pos + tail[chain])


def _greedy_path(pos: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Indices of the matches a greedy left-to-right parse takes.

    Each taken match at ``pos[k]`` is followed by the first candidate at or after its
    end, ``f(k)``. The orbit of candidate 0 under ``f`` is collected by pointer
    doubling: after step s the set holds ``f^i(0)`` for ``i < 2^s`` and ``jump = f^(2^s)``.
    """
    m = pos.size
    if m == 0:
        return np.zeros(0, np.int64)
    jump = np.append(np.searchsorted(pos, pos + length), m)  # (m + 1,), m is "no further match"
    taken = np.zeros(1, dtype=np.int64)
    while True:
        reach = jump[taken]
        reach = reach[reach < m]
        if reach.size == 0:
            return np.sort(taken)
        taken = np.concatenate([taken, reach])
        jump = jump[jump]


def _assemble(buf: np.ndarray, start: np.ndarray, length: np.ndarray, dist: np.ndarray) -> bytes:
    """Lay out literal runs and back references (sorted by ``start``) as LZF bytes.

    Output order: literal gap 0, reference 0, gap 1, reference 1, ..., last gap. A gap
    of g bytes becomes ceil(g / 32) runs, each a control byte (size - 1) and its bytes.
    """
    n = buf.size
    g_start = np.concatenate([[0], start + length])  # (K + 1,)
    g_len = np.concatenate([start, [n]]) - g_start
    g_runs = (g_len + _MAX_LIT - 1) // _MAX_LIT
    code = length - 2
    r_size = np.where(code < 7, 2, 3)  # (K,)
    sizes = np.zeros(2 * len(g_len) - 1, dtype=np.int64)
    sizes[0::2], sizes[1::2] = g_len + g_runs, r_size
    offset = np.concatenate([[0], np.cumsum(sizes)])  # segment start in the output
    out = np.zeros(int(offset[-1]), dtype=np.uint8)
    g_off, r_off = offset[0:-1:2], offset[1:-1:2]
    # literal runs: control bytes, then the copied bytes
    run_gap = np.repeat(np.arange(len(g_len)), g_runs)
    run_idx = np.arange(run_gap.size) - np.repeat(np.cumsum(g_runs) - g_runs, g_runs)
    run_size = np.minimum(_MAX_LIT, g_len[run_gap] - run_idx * _MAX_LIT)
    out[g_off[run_gap] + run_idx * (_MAX_LIT + 1)] = run_size - 1
    q = np.arange(int(g_len.sum())) - np.repeat(np.cumsum(g_len) - g_len, g_len)  # index inside its gap
    out[np.repeat(g_off, g_len) + q + q // _MAX_LIT + 1] = buf[np.repeat(g_start, g_len) + q]
    # back references: LLLooooo oooooooo, or 111ooooo LLLLLLLL oooooooo for long ones
    off = dist - 1
    out[r_off] = (np.minimum(code, 7) << 5) | (off >> 8)
    long_ = code >= 7
    out[r_off[long_] + 1] = code[long_] - 7
    out[r_off + r_size - 1] = off & 0xFF
    return out.tobytes()


def lzf_compress(data: bytes) -> bytes:
    """Encode bytes as a valid LZF stream (greedy parse over nearest earlier 3-byte repeats).

    Every step is vectorized: match finding (:func:`_match_candidates`), match lengths
    (:func:`_match_lengths`), the greedy parse (:func:`_greedy_path`) and the byte
    layout (:func:`_assemble`).

    Args:
        data: the bytes to compress.
    Returns:
        LZF bytes that liblzf's ``lzf_decompress`` (and :func:`lzf_decompress`) accept.
    """
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    if buf.size == 0:
        return b""
    pos, ref = _match_candidates(buf)
    length = _match_lengths(buf, pos, ref)
    k = _greedy_path(pos, length)
    return _assemble(buf, pos[k], length[k], pos[k] - ref[k])


# --------------------------------------------------------------------------- header
def _split_header(raw: bytes, path) -> tuple[dict, int]:
    """Parse the ASCII header up to and including the ``DATA`` line.

    Returns:
        (header, offset): keyword -> list of words, and the byte offset of the data.
    """
    header: dict[str, list[str]] = {}
    pos = 0
    while pos < len(raw):
        nl = raw.find(b"\n", pos)
        end = len(raw) if nl < 0 else nl + 1
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise ValueError(f"{path}: garbled PCD header (non-ASCII bytes before the DATA line)") from None
        pos = end
        if not line or line.startswith("#"):
            continue
        words = line.split()
        header[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            return header, pos
    raise ValueError(f"{path}: garbled PCD header (no DATA line found)")


def _ints(header: dict, key: str, path, default=None) -> list[int]:
    """Integer values of a header line; ``default`` when the line is absent."""
    if key not in header:
        if default is None:
            raise ValueError(f"{path}: garbled PCD header (missing {key} line)")
        return default
    try:
        return [int(w) for w in header[key]]
    except ValueError:
        raise ValueError(f"{path}: garbled PCD header "
                         f"({key} {' '.join(header[key])!r} is not integers)") from None


def _parse_fields(header: dict, path) -> tuple[list[str], np.dtype, list[int], int, str]:
    """Field names, packed record dtype (fields named f0, f1, ...), counts, points, encoding."""
    names = header.get("FIELDS")
    if not names:
        raise ValueError(f"{path}: garbled PCD header (missing FIELDS line)")
    sizes = _ints(header, "SIZE", path)
    types = [t.upper() for t in header.get("TYPE", [])]
    counts = _ints(header, "COUNT", path, default=[1] * len(names))
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise ValueError(f"{path}: garbled PCD header (FIELDS, SIZE, TYPE and COUNT differ in length: "
                         f"{len(names)}, {len(sizes)}, {len(types)}, {len(counts)})")
    formats = []
    for name, t, s, c in zip(names, types, sizes, counts):
        if (t, s) == ("F", 2):
            raise ValueError(f"{path}: PCD field {name!r} has TYPE F SIZE 2, which the PCD format does not "
                             "define (floats are 4 or 8 bytes); write the cloud again with float32 fields")
        if (t, s) not in _TYPES:
            raise ValueError(f"{path}: unsupported PCD field {name!r}: TYPE {t} SIZE {s}")
        if c < 1:
            raise ValueError(f"{path}: PCD field {name!r} has COUNT {c}")
        try:
            np.dtype((_TYPES[(t, s)], (c,)))
        except (ValueError, TypeError, OverflowError):
            raise ValueError(f"{path}: PCD field {name!r} has COUNT {c}, too many values for one "
                             "record") from None
        formats.append((_TYPES[(t, s)], (c,)) if c > 1 else _TYPES[(t, s)])
    seen: set = set()
    for name in names:
        if name.lower() in _READ_FIELDS and name.lower() in seen:
            raise ValueError(f"{path}: garbled PCD header (field {name.lower()!r} appears twice in FIELDS "
                             f"{' '.join(names)})")
        seen.add(name.lower())
    try:
        dtype = np.dtype({"names": [f"f{k}" for k in range(len(names))], "formats": formats})
    except (ValueError, TypeError, OverflowError) as err:
        raise ValueError(f"{path}: garbled PCD header (no record type for these fields: {err})") from None
    width = _ints(header, "WIDTH", path)[0] if header.get("WIDTH") else None
    height = _ints(header, "HEIGHT", path, default=[1])[0]
    points = _ints(header, "POINTS", path, default=[(width or 0) * height])[0]
    if points < 0:
        raise ValueError(f"{path}: garbled PCD header (POINTS {points})")
    if width is not None and points != width * height:
        raise ValueError(f"{path}: garbled PCD header (POINTS {points} is not WIDTH {width} x "
                         f"HEIGHT {height})")
    encoding = header["DATA"][0].lower() if header["DATA"] else ""
    return names, dtype, counts, points, encoding


# --------------------------------------------------------------------------- body decoders
def _decode_ascii(body: bytes, dtype: np.dtype, npts: int, path) -> dict[int, np.ndarray]:
    """Columns (field index -> (N, count) float64) of an ascii body."""
    ncol = sum(int(np.prod(dtype[k].shape or (1,))) for k in range(len(dtype)))
    try:
        values = np.array(body.split()[:npts * ncol], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: ascii PCD data holds a value that is not a number") from None
    if values.size < npts * ncol:
        raise ValueError(f"{path}: truncated PCD: {values.size} ascii values for {npts} points x {ncol} "
                         "columns")
    table = values.reshape(npts, ncol)
    cols, c0 = {}, 0
    for k in range(len(dtype)):
        c = int(np.prod(dtype[k].shape or (1,)))
        cols[k], c0 = table[:, c0:c0 + c], c0 + c
    return cols


def _decode_binary(body: bytes, dtype: np.dtype, npts: int, path) -> dict[int, np.ndarray]:
    """Columns of a binary body (packed records, row-major)."""
    need = npts * dtype.itemsize
    if len(body) < need:
        raise ValueError(f"{path}: truncated PCD: {len(body)} data bytes, {need} needed for {npts} points")
    rec = np.frombuffer(body, dtype=dtype, count=npts)
    return {k: rec[f"f{k}"].reshape(npts, int(np.prod(dtype[k].shape or (1,)))) for k in range(len(dtype))}


def _decode_compressed(body: bytes, dtype: np.dtype, npts: int, path) -> dict[int, np.ndarray]:
    """Columns of a binary_compressed body (uint32 sizes, then LZF of the column-wise block)."""
    if len(body) < 8:
        raise ValueError(f"{path}: truncated PCD: binary_compressed data lacks its 8-byte size header")
    csize, usize = struct.unpack("<II", body[:8])
    if len(body) < 8 + csize:
        raise ValueError(f"{path}: truncated PCD: {len(body) - 8} compressed bytes, header says {csize}")
    need = npts * dtype.itemsize
    if usize < need:
        raise ValueError(f"{path}: binary_compressed size {usize} is less than {need} for {npts} points")
    if usize > need:
        raise ValueError(f"{path}: binary_compressed size {usize} is more than the {need} bytes of {npts} "
                         f"points of {dtype.itemsize} bytes")
    if usize > MAX_DECODED_BYTES:
        raise ValueError(f"{path}: binary_compressed size {usize} is more than the {MAX_DECODED_BYTES} bytes "
                         "this reader decodes")
    if usize > LZF_MAX_RATIO * csize:
        raise ValueError(f"{path}: binary_compressed size {usize} cannot come from {csize} compressed bytes "
                         f"(LZF expands at most {LZF_MAX_RATIO} times)")
    try:
        raw = _fast_lzf_decompress(body[8:8 + csize], usize)
    except ValueError as err:
        raise ValueError(f"{path}: corrupt binary_compressed data: {err}") from None
    cols, off = {}, 0
    for k in range(len(dtype)):
        sub = dtype[k].base if dtype[k].shape else dtype[k]
        c = int(np.prod(dtype[k].shape or (1,)))
        cols[k] = np.frombuffer(raw, dtype=sub, count=npts * c, offset=off).reshape(npts, c)
        off += npts * c * sub.itemsize
    return cols


_DECODERS = {"ascii": _decode_ascii, "binary": _decode_binary, "binary_compressed": _decode_compressed}


# --------------------------------------------------------------------------- public API
def read_pcd(path) -> np.ndarray:
    """Read a PCD file's x, y, z and intensity.

    Args:
        path: a ``.pcd`` file (ascii, binary or binary_compressed).
    Returns:
        (N, 4) float32 array x, y, z (metres), intensity (as stored; 0 if the file has
        none). Rows with NaN in any of the four are dropped.
    Raises:
        FileNotFoundError: no such file.
        ValueError: truncated data, unknown DATA encoding, missing x/y/z, garbled header;
            the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"PCD file not found: {path}")
    raw = path.read_bytes()
    header, offset = _split_header(raw, path)
    names, dtype, counts, npts, encoding = _parse_fields(header, path)
    if encoding not in _DECODERS:
        raise ValueError(f"{path}: unknown PCD DATA encoding {encoding!r} (expected one of {ENCODINGS})")
    index = {}
    for k, name in enumerate(names):
        index.setdefault(name.lower(), k)
    missing = [a for a in ("x", "y", "z") if a not in index]
    if missing:
        raise ValueError(f"{path}: PCD lacks field(s) {missing} (FIELDS {' '.join(names)})")
    cols = _DECODERS[encoding](raw[offset:], dtype, npts, path)
    out = np.zeros((npts, 4), dtype=np.float32)  # (N, 4)
    for c, name in enumerate(("x", "y", "z", "intensity")):
        if name in index:
            if counts[index[name]] != 1:
                raise ValueError(f"{path}: PCD field {name!r} has COUNT {counts[index[name]]}, expected 1")
            out[:, c] = cols[index[name]][:, 0]
    return out[~np.isnan(out).any(axis=1)]


_HEADER = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
           "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
           "POINTS {n}\nDATA {data}\n")


def write_pcd(path, points, data: str = "binary") -> None:
    """Write points as a PCD v0.7 file with float32 fields ``x y z intensity`` (SIZE 4, TYPE F).

    Args:
        path: output file.
        points: (N, 3) or (N, 4) array x, y, z (metres)[, intensity (0-255)]; intensity 0
            when absent. Values are stored as float32.
        data: ``"ascii"``, ``"binary"`` or ``"binary_compressed"``.
    """
    if data not in ENCODINGS:
        raise ValueError(f"{path}: unknown PCD DATA encoding {data!r} (expected one of {ENCODINGS})")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4):
        raise ValueError(f"{path}: points must be (N, 3) or (N, 4), got shape {pts.shape}")
    table = np.zeros((len(pts), 4), dtype="<f4")  # (N, 4) x, y, z, intensity
    table[:, :pts.shape[1]] = pts
    head = _HEADER.format(n=len(pts), data=data).encode("ascii")
    if data == "ascii":
        buf = io.BytesIO()
        np.savetxt(buf, table.astype(np.float64), fmt="%.9g")  # 9 digits: float32 round trip is exact
        body = buf.getvalue()
    elif data == "binary":
        body = table.tobytes()  # row-major records x y z intensity
    else:
        block = np.ascontiguousarray(table.T).tobytes()  # column-wise: all x, then all y, ...
        packed = lzf_compress(block)
        body = struct.pack("<II", len(packed), len(block)) + packed
    Path(path).write_bytes(head + body)
