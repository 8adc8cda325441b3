"""The PLY reader: ascii and binary vertex elements, and one-line errors for bad files."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.importing import import_write_ply

from bevbuild.errors import BevbuildError
from bevbuild.importers.ply import read_ply


def _columns(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "x": rng.normal(0, 30, n).astype(np.float32),
        "y": rng.normal(0, 30, n).astype(np.float32),
        "z": rng.normal(0, 2, n).astype(np.float32),
        "range": rng.uniform(0, 100, n),  # float64
        "ObjIdx": rng.integers(0, 2**32, n, dtype=np.uint64).astype(np.uint32),
        "ring": rng.integers(-5, 5, n).astype(np.int32),
        "ObjTag": rng.integers(0, 29, n).astype(np.uint8),
    }


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("trailing", [False, True])
def test_reads_every_type_back_exactly(tmp_path, fmt, trailing):
    columns = _columns()
    path = import_write_ply(
        tmp_path / "a.ply", columns, fmt, comments=("written by a test",), trailing_element=trailing
    )
    out = read_ply(path)
    assert list(out) == list(columns)
    for name, values in columns.items():
        assert out[name].dtype == values.dtype, name
        np.testing.assert_array_equal(out[name], values)


def test_xyz_agree_with_open3d(tmp_path):
    from bevbuild.open3d_loader import open3d

    o3d = open3d()
    columns = _columns(500, seed=4)
    path = import_write_ply(tmp_path / "b.ply", columns, "binary_little_endian")
    reference = np.asarray(o3d.io.read_point_cloud(str(path)).points)
    ours = np.stack([read_ply(path)[c] for c in "xyz"], axis=1)
    np.testing.assert_allclose(ours, reference, rtol=0, atol=0)


def test_empty_vertex_element(tmp_path):
    columns = {k: v[:0] for k, v in _columns().items()}
    for fmt in ("ascii", "binary_little_endian"):
        out = read_ply(import_write_ply(tmp_path / f"{fmt}.ply", columns, fmt))
        assert all(len(v) == 0 for v in out.values())


GOOD_HEAD = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty uint ObjTag\n"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"plx\nformat ascii 1.0\nend_header\n", "bad PLY header: line 1: expected 'ply'"),
        (GOOD_HEAD.encode() + b"1 2\n3 4\n", "bad PLY header: line 6: expected one of"),
        (b"ply\nelement vertex 1\nproperty float x\nend_header\n1\n", "line 2: expected one of"),
        (b"ply\nformat binary_middle_endian 1.0\nend_header\n", "don't understand format"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n1\n",
            "field type 'float128' not in",
        ),
        (b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex' element"),
        (b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n", "line 3: expected integer"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar int idx\nend_header\n"
            b"1 5\n",
            "list properties in 'vertex' are not supported",
        ),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nend_header\n\n", "'vertex' has no properties"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\n"
            b"end_header\n1 2\n",
            "two properties with same name",
        ),
        (
            GOOD_HEAD.encode() + b"end_header\n1 2\n3\n",
            "row 1: property 'ObjTag': early end-of-line",
        ),
        (GOOD_HEAD.encode() + b"end_header\n1 2\n3 4 5\n", "row 1: expected end-of-line"),
        (GOOD_HEAD.encode() + b"end_header\n1 2\n3 x\n", "row 1: property 'ObjTag': malformed"),
        (GOOD_HEAD.encode() + b"end_header\n1 2\n3 4.5\n", "row 1: property 'ObjTag': malformed"),
        (GOOD_HEAD.encode().replace(b"uint", b"uchar") + b"end_header\n1 2\n3 300\n", "300"),
        (
            GOOD_HEAD.replace("ascii", "binary_little_endian").encode()
            + b"end_header\n"
            + bytes(9),
            "bad PLY: element 'vertex': row 1: early end-of-file",
        ),
    ],
)
def test_bad_files_are_one_line_errors_naming_the_file(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(BevbuildError, match=message) as err:
        read_ply(path)
    assert err.value.path == path
    assert "\n" not in str(err.value)
