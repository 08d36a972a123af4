"""PCD read/write in all three encodings and the LZF codec behind binary_compressed.

pypcd4 (an independent reader and writer, with its own LZF codec) checks that the files we
write are standard PCD and that we read standard PCD files as they are.
"""
import re
import struct
from pathlib import Path

import numpy as np
import pytest

from v2xwam_lite.data import pcd, read_pcd, write_pcd
from v2xwam_lite.data.pcd import lzf_compress, lzf_decompress

DATA_SAMPLES = Path(__file__).resolve().parents[1] / "data_samples"
FIELDS = ("x", "y", "z", "intensity")


def _cloud(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0.0, 30.0, (n, 3))
    xyz[: n // 4, 2] = -1.75  # a flat ground patch: repeated values LZF can compress
    inten = rng.integers(0, 256, (n, 1))
    return np.concatenate([xyz, inten], axis=1).astype(np.float32)


def _header(fields, sizes, types, n, data, counts=None):
    counts = counts or [1] * len(fields)
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(fields)}\n"
            f"SIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


# --------------------------------------------------------------------------- LZF
def test_lzf_decodes_hand_built_streams():
    # literal "abc" (control 2), then a back reference of 6 bytes from 3 back:
    # control (6 - 2) << 5 | (offset 2 >> 8) = 128, offset byte 2 -> "abcabcabc"
    assert lzf_decompress(bytes([2, 97, 98, 99, 128, 2])) == b"abcabcabc"
    # literal "a", then a long reference of 20 bytes from 1 back: 0xE0, 20 - 2 - 7 = 11, offset 0
    assert lzf_decompress(bytes([0, 97, 0xE0, 11, 0])) == b"a" * 21


@pytest.mark.parametrize("kind", ["random", "repetitive", "short", "empty"])
def test_lzf_round_trip(kind):
    rng = np.random.default_rng(3)
    data = {"random": rng.integers(0, 256, 50_000, dtype=np.uint8).tobytes(),
            "repetitive": b"\x00" * 30_000 + b"point cloud " * 2_000 + bytes(range(256)) * 40,
            "short": b"ab", "empty": b""}[kind]
    packed = lzf_compress(data)
    assert lzf_decompress(packed, len(data)) == data
    assert pcd._fast_lzf_decompress(packed, len(data)) == data          # the C decoder, when present
    if kind == "random":  # incompressible: literal runs cost 1 control byte per 32 bytes
        assert len(packed) <= len(data) + len(data) // 32 + 1
    if kind == "repetitive":
        assert len(packed) < 0.05 * len(data)


def test_lzf_rejects_corrupt_streams():
    with pytest.raises(ValueError, match="before the start"):
        lzf_decompress(bytes([0, 97, 32, 5]))  # reference 6 bytes back after 1 byte of output
    with pytest.raises(ValueError, match="passes the end"):
        lzf_decompress(bytes([5, 1, 2]))
    with pytest.raises(ValueError, match="expected 4"):
        lzf_decompress(bytes([2, 1, 2, 3]), expected_size=4)
    for stream, size, message in ((bytes([0, 97, 32, 5]), 8, "before the start"),
                                  (bytes([2, 1, 2, 3]), 4, "expected 4")):
        with pytest.raises(ValueError, match=message):                  # the same faults named either way
            pcd._fast_lzf_decompress(stream, size)


# --------------------------------------------------------------------------- PCD round trips
@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_round_trip_is_bit_exact(tmp_path, data):
    pts = _cloud()
    path = tmp_path / f"{data}.pcd"
    write_pcd(path, pts, data=data)
    back = read_pcd(path)
    assert back.dtype == np.float32 and back.shape == pts.shape
    assert np.array_equal(back.view(np.uint32), pts.view(np.uint32))
    assert f"\nDATA {data}\n".encode() in path.read_bytes()[:400]


def test_xyz_only_input_gets_zero_intensity_and_empty_cloud(tmp_path):
    write_pcd(tmp_path / "a.pcd", np.array([[1.0, 2.0, 3.0]]), data="binary_compressed")
    np.testing.assert_array_equal(read_pcd(tmp_path / "a.pcd"), [[1.0, 2.0, 3.0, 0.0]])
    write_pcd(tmp_path / "e.pcd", np.zeros((0, 4)), data="binary_compressed")
    assert read_pcd(tmp_path / "e.pcd").shape == (0, 4)


def test_binary_compressed_layout_is_column_wise(tmp_path):
    pts = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], dtype=np.float32)
    write_pcd(tmp_path / "c.pcd", pts, data="binary_compressed")
    raw = tmp_path.joinpath("c.pcd").read_bytes()
    body = raw[raw.index(b"DATA binary_compressed\n") + 23:]
    csize, usize = struct.unpack("<II", body[:8])
    assert usize == 32 and csize == len(body) - 8
    column_wise = np.array([1, 5, 2, 6, 3, 7, 4, 8], dtype="<f4").tobytes()
    assert lzf_decompress(body[8:], usize) == column_wise


# --------------------------------------------------------------------------- hand-made files
def test_hand_written_ascii_with_extra_field_and_nan_row(tmp_path):
    text = ("# .PCD v0.7\nVERSION 0.7\nFIELDS intensity x y z ring\nSIZE 4 4 4 4 2\nTYPE F F F F U\n"
            "COUNT 1 1 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n"
            "12 1.5 -2.25 0.5 7\n"
            "40 nan 1 1 3\n"
            "255 -10 20 -1.75 31\n")
    path = tmp_path / "hand.pcd"
    path.write_text(text)
    np.testing.assert_array_equal(read_pcd(path), np.array(
        [[1.5, -2.25, 0.5, 12.0], [-10.0, 20.0, -1.75, 255.0]], dtype=np.float32))


def test_hand_written_binary_mixed_types_any_order(tmp_path):
    # ring u16, x f64, y f32, z f32, intensity u8, label i32 with COUNT 2 (tolerated extra field)
    rows = [(3, 1.25, -4.0, 0.5, 200, (7, -7)), (9, -8.5, 2.0, -1.0, 17, (0, 1))]
    body = b"".join(struct.pack("<HdffBii", r, x, y, z, i, *lab) for r, x, y, z, i, lab in rows)
    head = _header(["ring", "x", "y", "z", "intensity", "label"], [2, 8, 4, 4, 1, 4],
                   ["U", "F", "F", "F", "U", "I"], 2, "binary", counts=[1, 1, 1, 1, 1, 2])
    path = tmp_path / "mixed.pcd"
    path.write_bytes(head + body)
    np.testing.assert_array_equal(read_pcd(path), [[1.25, -4.0, 0.5, 200.0], [-8.5, 2.0, -1.0, 17.0]])


def test_hand_written_binary_compressed_with_literal_runs(tmp_path):
    # an LZF stream built by hand from literal runs only (control byte = run length - 1)
    cols = np.array([[1.0, -2.0], [3.0, 4.0], [5.0, -6.0]], dtype="<f4")  # x, y, z of 2 points, no intensity
    block = cols.tobytes()  # column-wise: x0 x1 y0 y1 z0 z1
    stream = b"".join(bytes([len(block[s:s + 32]) - 1]) + block[s:s + 32] for s in range(0, len(block), 32))
    head = _header(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 2, "binary_compressed")
    path = tmp_path / "hand_c.pcd"
    path.write_bytes(head + struct.pack("<II", len(stream), len(block)) + stream)
    np.testing.assert_array_equal(read_pcd(path), [[1.0, 3.0, 5.0, 0.0], [-2.0, 4.0, -6.0, 0.0]])


# --------------------------------------------------------------------------- bad input
def _named(path):
    return re.escape(str(path))


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_truncated_file_names_the_file(tmp_path, data):
    path = tmp_path / f"cut_{data}.pcd"
    write_pcd(path, _cloud(300), data=data)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 200])
    with pytest.raises(ValueError, match=_named(path) + ".*truncated"):
        read_pcd(path)


def test_unknown_encoding_missing_x_and_garbled_header(tmp_path):
    unknown = tmp_path / "unknown.pcd"
    unknown.write_bytes(_header(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 0, "binary_lzma"))
    with pytest.raises(ValueError, match=_named(unknown) + ".*unknown PCD DATA encoding 'binary_lzma'"):
        read_pcd(unknown)
    no_x = tmp_path / "no_x.pcd"
    no_x.write_bytes(_header(["y", "z", "intensity"], [4, 4, 4], ["F", "F", "F"], 1, "ascii") + b"1 2 3\n")
    with pytest.raises(ValueError, match=_named(no_x) + r".*\['x'\]"):
        read_pcd(no_x)
    garbled = tmp_path / "garbled.pcd"
    garbled.write_bytes(_header(["x", "y", "z"], [4, 4], ["F", "F", "F"], 1, "ascii") + b"1 2 3\n")
    with pytest.raises(ValueError, match=_named(garbled) + ".*garbled PCD header"):
        read_pcd(garbled)
    no_data = tmp_path / "no_data.pcd"
    no_data.write_bytes(b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n")
    with pytest.raises(ValueError, match=_named(no_data) + ".*no DATA line"):
        read_pcd(no_data)
    with pytest.raises(FileNotFoundError, match="absent.pcd"):
        read_pcd(tmp_path / "absent.pcd")
    with pytest.raises(ValueError, match="unknown PCD DATA encoding"):
        write_pcd(tmp_path / "w.pcd", _cloud(3), data="lzma")


# --------------------------------------------------------------------------- standard PCD (pypcd4)
@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize("n", [0, 1, 3000])
def test_pypcd4_reads_what_we_write(tmp_path, data, n):
    from pypcd4 import PointCloud

    pts = _cloud(max(n, 1))[:n]
    path = tmp_path / f"{data}_{n}.pcd"
    write_pcd(path, pts, data=data)
    cloud = PointCloud.from_path(path)
    assert cloud.fields == FIELDS and all(np.dtype(t) == np.float32 for t in cloud.types)
    theirs = cloud.numpy(FIELDS)
    assert theirs.shape == (n, 4)
    assert np.array_equal(theirs.astype(np.float32).view(np.uint32), read_pcd(path).view(np.uint32))
    assert np.array_equal(read_pcd(path), pts)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_read_pcd_reads_pypcd4_files(tmp_path, encoding):
    from pypcd4 import Encoding, PointCloud

    pts = _cloud(1500, seed=4)
    path = tmp_path / f"pypcd4_{encoding}.pcd"
    PointCloud.from_xyzi_points(pts).save(path, encoding=Encoding(encoding))
    assert np.array_equal(read_pcd(path), pts)


def test_written_header_declares_float32_fields(tmp_path):
    path = tmp_path / "h.pcd"
    write_pcd(path, _cloud(5), data="binary_compressed")
    head = path.read_bytes()[:300].decode("ascii", errors="replace")
    assert "\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n" in head


def test_two_byte_float_field_is_refused_naming_the_file(tmp_path):
    # a field the PCD format does not define: floats are 4 or 8 bytes
    path = tmp_path / "half.pcd"
    xyz = np.array([[1.0, 2.0, 3.0]], dtype="<f2")
    path.write_bytes(_header(["x", "y", "z"], [2, 2, 2], ["F", "F", "F"], 1, "binary") + xyz.tobytes())
    with pytest.raises(ValueError, match=_named(path) + ".*'x' has TYPE F SIZE 2.*4 or 8 bytes"):
        read_pcd(path)


def test_pypcd4_reads_every_shipped_cloud():
    """Every cloud in data_samples/ is standard PCD: pypcd4 reads it and agrees with read_pcd."""
    from pypcd4 import PointCloud

    paths = sorted(DATA_SAMPLES.glob("*-side/velodyne/*.pcd"))
    assert len(paths) >= 2
    for path in paths:
        theirs = PointCloud.from_path(path).numpy(FIELDS).astype(np.float32)
        assert np.array_equal(theirs, read_pcd(path)), path


def _no_decoding(monkeypatch):
    """Make any LZF decoding fail the test: the size checks must come before it."""
    def refuse(*args, **kwargs):
        raise AssertionError("the LZF stream was decoded before its declared size was checked")

    monkeypatch.setattr(pcd, "_c_lzf_decompress", refuse)
    monkeypatch.setattr(pcd, "lzf_decompress", refuse)


@pytest.mark.parametrize("points, usize", [(2, 0xFFFFFFFF),                  # 4 GiB declared for 2 points
                                           ((1 << 28) - 1, ((1 << 28) - 1) * 16)])  # and for 268 M points
def test_binary_compressed_sizes_are_checked_before_decoding(tmp_path, monkeypatch, points, usize):
    block = np.arange(8, dtype="<f4").tobytes()                  # 2 points x 4 fields, column-wise
    stream = lzf_compress(block)
    path = tmp_path / "huge.pcd"
    path.write_bytes(_header(list(FIELDS), [4] * 4, ["F"] * 4, points, "binary_compressed")
                     + struct.pack("<II", len(stream), usize) + stream)
    _no_decoding(monkeypatch)
    with pytest.raises(ValueError, match=_named(path) + f".*binary_compressed.*{usize}"):
        read_pcd(path)


def test_points_that_disagree_with_width_times_height_name_the_file(tmp_path):
    path = tmp_path / "wh.pcd"
    path.write_bytes(_header(["x", "y", "z"], [4, 4, 4], ["F", "F", "F"], 3, "ascii").replace(
        b"POINTS 3", b"POINTS 2") + b"1 2 3\n4 5 6\n")
    with pytest.raises(ValueError, match=_named(path) + r".*POINTS 2.*WIDTH 3 x HEIGHT 1"):
        read_pcd(path)


@pytest.mark.parametrize("fields", [["x", "y", "z", "x"], ["x", "y", "z", "intensity", "Intensity"]])
def test_a_field_named_twice_names_the_file_and_field(tmp_path, fields):
    path = tmp_path / "twice.pcd"
    row = " ".join(["1"] * len(fields))
    head = _header(fields, [4] * len(fields), ["F"] * len(fields), 1, "ascii")
    path.write_bytes(head + f"{row}\n".encode())
    with pytest.raises(ValueError, match=_named(path) + f".*{fields[-1].lower()!r}.*twice"):
        read_pcd(path)


def test_a_count_too_large_for_any_record_names_the_file(tmp_path):
    path = tmp_path / "count.pcd"
    path.write_bytes(_header(["x", "y", "z", "ring"], [4, 4, 4, 4], ["F", "F", "F", "F"], 1, "ascii",
                             counts=[1, 1, 1, 1 << 32]) + b"1 2 3 4\n")
    with pytest.raises(ValueError, match=_named(path) + ".*'ring'.*COUNT 4294967296"):
        read_pcd(path)
