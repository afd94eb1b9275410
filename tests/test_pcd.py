"""PCD (PCL's format): ASCII, binary and LZF-compressed files read as PCL writes them; an organised cloud's NaN pixels dropped."""
import numpy as np
import pytest

from meshreg.errors import MeshregError
from meshreg.pcd import lzf_decompress, read_pcd
from meshreg.scan import load_scan, save_scan


def lzf_compress(data: bytes) -> bytes:
    """A greedy LZF compressor (liblzf's format: literal runs of up to 32 bytes, back references of 3-264 bytes up to
    8 KiB back), to make the files PCL's ``binary_compressed`` writer would."""
    out, lit, i, last = bytearray(), bytearray(), 0, {}

    def flush():
        for k in range(0, len(lit), 32):
            chunk = lit[k:k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        lit.clear()

    while i < len(data):
        key = data[i:i + 3]
        ref = last.get(key) if len(key) == 3 else None
        last[key] = i
        if ref is not None and 0 < i - ref <= 8192:
            length = 3
            while i + length < len(data) and length < 264 and data[ref + length] == data[i + length]:
                length += 1
            flush()
            off, n = i - ref - 1, length - 2
            if n < 7:
                out.append((n << 5) | (off >> 8))
            else:
                out.extend([(7 << 5) | (off >> 8), n - 7])
            out.append(off & 0xFF)
            i += length
        else:
            lit.append(data[i])
            i += 1
    flush()
    return bytes(out)


def _header(fields, types, n, data, width=None, height=1):
    sizes = " ".join(t[1:] for t in types)
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {sizes}\n"
            f"TYPE {' '.join(t[0] for t in types)}\nCOUNT {' '.join('1' for _ in fields)}\nWIDTH {width or n}\nHEIGHT {height}\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


@pytest.fixture
def cloud(rng):
    pts = rng.normal(size=(400, 3))
    return pts, pts / np.linalg.norm(pts, axis=1, keepdims=True), rng.integers(0, 2**24, size=400)


def test_lzf_round_trip(rng):
    raw = np.repeat(rng.integers(0, 4, 3000, dtype=np.uint8), 5).tobytes() + bytes(rng.integers(0, 256, 500, dtype=np.uint8)) + b"\0" * 700
    packed = lzf_compress(raw)
    assert len(packed) < len(raw) // 2
    assert lzf_decompress(packed, len(raw)) == raw
    with pytest.raises(ValueError):
        lzf_decompress(packed[: len(packed) // 2], len(raw))


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_pcd_as_pcl_writes_it(tmp_path, cloud, data):
    """x y z, a packed colour (U4) and normals, float32 and float64 fields; each layout reads the same."""
    pts, nrm, rgb = cloud
    fields = ["x", "y", "z", "rgb", "normal_x", "normal_y", "normal_z", "curvature"]
    types = ["F8", "F8", "F8", "U4", "F4", "F4", "F4", "F4"]
    cols = [pts[:, 0], pts[:, 1], pts[:, 2], rgb, nrm[:, 0], nrm[:, 1], nrm[:, 2], np.zeros(len(pts))]
    dt = [np.dtype("<" + {"F": "f", "U": "u"}[t[0]] + t[1:]) for t in types]
    if data == "ascii":
        body = "".join(" ".join(f"{c[i]:.9g}" if d.kind == "f" else str(int(c[i])) for c, d in zip(cols, dt)) + "\n" for i in range(len(pts))).encode()
    elif data == "binary":
        rec = np.empty(len(pts), np.dtype([(f, d) for f, d in zip(fields, dt)]))
        for f, c in zip(fields, cols):
            rec[f] = c
        body = rec.tobytes()
    else:
        raw = b"".join(np.asarray(c, d).tobytes() for c, d in zip(cols, dt))
        packed = lzf_compress(raw)
        body = np.array([len(packed), len(raw)], "<u4").tobytes() + packed
    p = tmp_path / "scan.pcd"
    p.write_bytes(_header(fields, types, len(pts), data) + body)
    s = load_scan(p)
    np.testing.assert_allclose(s.points, pts, atol=1e-7)
    np.testing.assert_allclose(s.normals, nrm, atol=1e-6)


def test_organised_cloud_drops_its_empty_pixels(tmp_path, cloud):
    pts, _, _ = cloud
    img = pts.copy()
    img[::3] = np.nan  # pixels without a return
    p = tmp_path / "depth.pcd"
    p.write_bytes(_header(["x", "y", "z"], ["F4"] * 3, len(img), "binary", width=20, height=20) + img.astype("<f4").tobytes())
    s = load_scan(p)
    np.testing.assert_allclose(s.points, pts[np.isfinite(img).all(1)], atol=1e-6)
    assert s.normals is None


def test_round_trip_and_bad_files(tmp_path, cloud):
    pts, nrm, _ = cloud
    save_scan(tmp_path / "out.pcd", pts, nrm)
    s = load_scan(tmp_path / "out.pcd")
    np.testing.assert_allclose(s.points, pts, atol=1e-6)
    np.testing.assert_allclose(s.normals, nrm, atol=1e-6)
    assert read_pcd(tmp_path / "out.pcd")[0].dtype == np.float64
    good = (tmp_path / "out.pcd").read_bytes()
    bad = {"truncated.pcd": good[:-50], "noxyz.pcd": good.replace(b"FIELDS x y z", b"FIELDS a b c"),
           "words.pcd": _header(["x", "y", "z"], ["F4"] * 3, 200, "ascii") + b"a b c\n" * 200,
           "nodata.pcd": b"VERSION 0.7\nFIELDS x y z\n", "allnan.pcd": _header(["x", "y", "z"], ["F4"] * 3, 200, "binary") + np.full((200, 3), np.nan, "<f4").tobytes(),
           "lzf.pcd": _header(["x", "y", "z"], ["F4"] * 3, 200, "binary_compressed") + np.array([50, 2400], "<u4").tobytes() + b"\x1f" * 50}
    for name, content in bad.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(MeshregError) as err:
            load_scan(p)
        assert "\n" not in str(err.value), name
        assert p.read_bytes() == content
