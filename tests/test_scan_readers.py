"""The NumPy scan readers (text, PCD, ASCII PLY) read what the plain readers (line by line, Open3D) read, bit for bit,
and leave the files they cannot read so to the plain readers (same results, same errors)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mdgd_pyg.errors import ScanReadError
from mdgd_pyg.io import read_scan, read_scan_data
from mdgd_pyg.io import scans as S

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"real data folder {DATA} is absent")


def same(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


# ============================================================================================== text
def text_variants(rng) -> dict[str, str]:
    pts = rng.normal(scale=3, size=(40, 3))
    rows17 = [[f"{v:.17g}" for v in r] for r in pts]
    rows6 = [[f"{v:.6f}" for v in r] for r in pts]
    ragged = [r + ["1"] * (k % 3) for k, r in enumerate(rows6)]
    odd = [["1_0", "+.5", "1."], ["1E5", "-1e-3", "INF"], ["NaN", "-nan", "infinity"], ["0", "-0", "00012.5000"]]
    return {
        "space17": "\n".join(" ".join(r) for r in rows17),
        "space6_nl": "\n".join(" ".join(r) for r in rows6) + "\n",
        "comma": "\n".join(",".join(r) for r in rows17) + "\n",
        "comma_space": "\n".join(", ".join(r) for r in rows6) + "\n",
        "tabs": "\n".join("\t".join(r) for r in rows6) + "\n",
        "crlf_header": "x y z\r\n" + "\r\n".join(" ".join(r) for r in rows6) + "\r\n",
        "comments_blank": "# made by a test\n\n//x\n" + "\n\n".join(" ".join(r) for r in rows6) + "\n  \n",
        "indented": "\n".join("  \t" + " ".join(r) + "  " for r in rows6),
        "extra_columns": "\n".join(" ".join(r) + " 0.5 7 red" for r in rows6) + "\n",
        "ragged_extra": "\n".join(" ".join(r) for r in ragged) + "\n",
        "leading_comma": "\n".join("," + ",".join(r) for r in rows6[:5]) + "\n" + " ".join(rows6[5]) + "\n",
        "nan_rows": "1 2 3\nnan nan nan\n4 5 6\ninf 1 2\n-.5 +.25 1e3\n",
        "odd_tokens": "\n".join(" ".join(r) for r in odd) + "\n",
        "csv_header_names": "X,Y,Z,intensity\n" + "\n".join(",".join(r) + ",9" for r in rows6),
        "nan_header": "nanometres x y z\n1 2 3\n",  # a "number line" with a bad token: an error
        "two_columns": "1 2 3\n4 5\n",
        "bad_token": "1 2 3\n4 5 six\n",
        "lone_cr": "1 2 3\r4 5 6\r",
        "form_feed": "1 2 3\x0c4 5 6\n",
        "non_ascii": "# caf\u00e9\n1 2 3\n",
        "unicode_digits": "\u0661 2 3\n",
        "only_header": "# x y z\nx y z\n",
        "empty": "",
    }


@pytest.mark.parametrize("name", list(text_variants(np.random.default_rng(0))))
@pytest.mark.parametrize("suffix", [".xyz", ".csv"])
def test_text_reader_matches_line_reader(tmp_path, name, suffix):
    content = text_variants(np.random.default_rng(0))[name]
    path = tmp_path / f"{name}{suffix}"
    path.write_bytes(content.encode())
    try:
        want = S._read_text_lines(path).points
    except (ScanReadError, ValueError) as err:
        want = err
    fast = S._text_numpy(path.read_bytes())
    if isinstance(want, Exception):
        assert fast is None  # left to the line reader, which gives the error
        with pytest.raises(ScanReadError) as info:
            read_scan_data(path)
        assert path.name in str(info.value)
        assert str(want) in str(info.value)
    else:
        if name in ("lone_cr", "form_feed", "non_ascii", "unicode_digits"):
            assert fast is None
        else:
            assert fast is not None and same(fast, want), name
        assert same(S._read_text(path).points, want)


def test_text_many_random_tokens_bit_identical(tmp_path):
    rng = np.random.default_rng(1)
    vals = np.concatenate([rng.normal(size=3000) * 10.0 ** rng.integers(-30, 30, 3000), rng.uniform(-1, 1, 3000)])
    fmts = ["{:.17g}", "{:.6f}", "{:.3e}", "{:g}", "{:.9E}", "{:.0f}"]
    lines = [" ".join(fmts[k % len(fmts)].format(v) for v in vals[3 * k: 3 * k + 3]) for k in range(len(vals) // 3)]
    path = tmp_path / "many.txt"
    path.write_text("\n".join(lines) + "\n")
    assert same(S._text_numpy(path.read_bytes()), S._read_text_lines(path).points)


# =============================================================================================== PCD
def pcd_file(path, fields, sizes, types, counts, data: bytes, n, datatype="binary"):
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {' '.join(fields)}\nSIZE {' '.join(map(str, sizes))}\n"
            f"TYPE {' '.join(types)}\nCOUNT {' '.join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {datatype}\n")
    path.write_bytes(head.encode() + data)
    return path


def check_pcd(path, fast_expected=True):
    o3d_scan = S._read_pcd_open3d(path, "?")
    fast = S._pcd_numpy(path.read_bytes())
    if not fast_expected:
        assert fast is None
        return
    assert fast is not None
    for a, b in ((fast.points, o3d_scan.points), (fast.colors, o3d_scan.colors), (fast.normals, o3d_scan.normals)):
        assert (a is None) == (b is None)
        if a is not None:
            assert same(np.asarray(a, np.float64), b)
    notes: list[str] = []
    got, want = read_scan_data(path, notes), S._clean(path, o3d_scan, [])
    for a, b in ((got.points, want.points), (got.colors, want.colors), (got.normals, want.normals)):
        assert (a is None and b is None) or same(a, b)


def test_pcd_binary_fields_types_and_padding(tmp_path):
    rng = np.random.default_rng(2)
    n = 300
    rec = np.zeros(n, dtype=[("i", "<u2"), ("z", "<f4"), ("x", "<f4"), ("pad", "<f4", (3,)), ("y", "<f4"),
                             ("rgb", "<u4"), ("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4")])
    for f in ("x", "y", "z", "normal_x", "normal_y", "normal_z"):
        rec[f] = rng.normal(size=n)
    rec["rgb"] = rng.integers(0, 2**24, n)
    rec["x"][5] = np.nan
    fields = ["intensity", "z", "x", "_", "y", "rgb", "normal_x", "normal_y", "normal_z"]
    sizes, types, counts = [2, 4, 4, 4, 4, 4, 4, 4, 4], list("UFFFFUFFF"), [1, 1, 1, 3, 1, 1, 1, 1, 1]
    check_pcd(pcd_file(tmp_path / "a.pcd", fields, sizes, types, counts, rec.tobytes(), n))
    for t, s in (("I", 1), ("I", 2), ("I", 4), ("U", 1), ("U", 4)):
        ints = rng.integers(0, 100, (n, 3)).astype(f"<{t.lower() if t == 'I' else 'u'}{s}")
        check_pcd(pcd_file(tmp_path / f"{t}{s}.pcd", "xyz", [s] * 3, t * 3, [1] * 3, ints.tobytes(), n))
    # Open3D reads 8-byte fields as zeros; those files stay with Open3D
    f8 = rng.normal(size=(n, 3))
    check_pcd(pcd_file(tmp_path / "f8.pcd", "xyz", [8] * 3, "FFF", [1] * 3, f8.tobytes(), n), fast_expected=False)


def test_pcd_ascii_and_compressed_and_truncated(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(3)
    pts, nrm = rng.normal(size=(200, 3)), rng.normal(size=(200, 3))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.normals = o3d.utility.Vector3dVector(nrm)
    o3d.io.write_point_cloud(str(tmp_path / "ascii.pcd"), pcd, write_ascii=True)
    check_pcd(tmp_path / "ascii.pcd")
    body = "\n".join(f"{a:.17g} {b:.17g} {c:.17g} 7" for a, b, c in pts) + "\n"
    check_pcd(pcd_file(tmp_path / "a17.pcd", ["x", "y", "z", "i"], [4] * 4, "FFFU", [1] * 4, body.encode(), 200,
                       "ascii"))
    pcd.colors = o3d.utility.Vector3dVector(rng.uniform(size=(200, 3)))
    o3d.io.write_point_cloud(str(tmp_path / "rgb.pcd"), pcd)
    check_pcd(tmp_path / "rgb.pcd")
    o3d.io.write_point_cloud(str(tmp_path / "rgb_ascii.pcd"), pcd, write_ascii=True)
    check_pcd(tmp_path / "rgb_ascii.pcd", fast_expected=False)  # float-packed colours in text: Open3D
    o3d.io.write_point_cloud(str(tmp_path / "lzf.pcd"), pcd, compressed=True)
    check_pcd(tmp_path / "lzf.pcd", fast_expected=False)
    assert same(read_scan(tmp_path / "lzf.pcd"), np.asarray(pcd.points).astype(np.float32).astype(np.float64))
    raw = (tmp_path / "rgb.pcd").read_bytes()
    (tmp_path / "trunc.pcd").write_bytes(raw[:-10])
    assert S._pcd_numpy(raw[:-10]) is None
    with pytest.raises(ScanReadError, match=r"trunc\.pcd: Open3D could not read this PCD file \(it declares 200"):
        read_scan(tmp_path / "trunc.pcd")
    short = pcd_file(tmp_path / "short.pcd", "xyz", [4] * 3, "FFF", [1] * 3, b"1 2 3\n", 2, "ascii")
    assert S._pcd_numpy(short.read_bytes()) is None  # fewer lines than points: Open3D's business


# =============================================================================================== PLY
@pytest.mark.parametrize("ending", ["\n", "\r\n", ""])
def test_ascii_ply_vertex_block(tmp_path, ending):
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(30, 3))
    head = "ply\nformat ascii 1.0\nelement camera 2\nproperty float a\nelement vertex 30\nproperty double x\n" \
           "property double y\nproperty double z\nend_header\n"
    body = ["1.5", "2.5"] + [" ".join(f"{v:.17g}" for v in r) for r in pts]
    (tmp_path / "a.ply").write_text(head + "\n".join(body) + ending, newline="")
    assert same(read_scan(tmp_path / "a.ply"), pts)
    (tmp_path / "short.ply").write_text(head + "\n".join(body[:-3]) + ending, newline="")
    with pytest.raises(ScanReadError, match=r"short\.ply: PLY (declares 30 vertices|vertex lines do not hold)"):
        read_scan(tmp_path / "short.ply")


# ========================================================================================= real data
@needs_data
def test_real_pcd_and_ply_match_open3d():
    import open3d as o3d

    files = sorted((DATA / "balm_lidar_scans0-88").glob("*.pcd"))[:6]
    files += sorted((DATA / "3dmatch_redkitchen_frag0-5" / "PointCloud").glob("*.ply"))[:2]
    files += sorted((DATA / "3dmatch_redkitchen_frag6-19_fused").glob("*.ply"))[:2]
    files += sorted((DATA / "stanford_bunny" / "data").glob("*.ply"))
    assert len(files) >= 20
    for f in files:
        ref = np.asarray(o3d.io.read_point_cloud(str(f)).points)
        assert same(read_scan(f), ref), f
