"""The files of :func:`mdgd_pyg.report.write_report`: the poses-file contract (keys are scan file names), names in
``report.json`` and ``graph.g2o``, and the fast paths of the merged cloud and the overview."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_pipeline import box_scans, fast

from mdgd_pyg.geometry import voxel_keys
from mdgd_pyg.io.g2o import read_g2o
from mdgd_pyg.io.poses import read_poses_json
from mdgd_pyg.io.scans import scan_display_names, write_ply
from mdgd_pyg.pipeline import register_scans
from mdgd_pyg.report import merged_cloud, write_report


@pytest.fixture(scope="module")
def file_result(tmp_path_factory):
    """Three box-world scans written as PLY, two of them with the same file name in different folders."""
    root = tmp_path_factory.mktemp("scans")
    scans, _ = box_scans(0)
    paths = [root / "a" / "scan.ply", root / "b" / "scan.ply", root / "third.ply"]
    for p, s in zip(paths, scans, strict=True):
        p.parent.mkdir(exist_ok=True)
        write_ply(p, s)
    # The pipeline's read stage does not call scan_display_names yet: pass the names explicitly.
    return register_scans(paths, names=scan_display_names(paths), **fast())


def test_poses_json_is_keyed_by_scan_file_names(file_result, tmp_path):
    r = file_result
    assert r.names == ["a/scan.ply", "b/scan.ply", "third.ply"] and r.placed.all()
    files = write_report(r, tmp_path / "out")
    poses = read_poses_json(files["poses.json"])
    assert list(poses) == r.names
    for i, name in enumerate(r.names):
        np.testing.assert_allclose(poses[name], r.poses[i], atol=1e-9)
    rep = json.loads(files["report.json"].read_text())
    assert rep["names"] == r.names and [s["name"] for s in rep["scans"]] == r.names
    assert {p["name_i"] for p in rep["pairs"]} <= set(r.names)


def test_g2o_names_each_vertex_in_a_comment(file_result, tmp_path):
    r = file_result
    path = write_report(r, tmp_path / "out", figure=False)["graph.g2o"]
    lines = path.read_text().splitlines()
    for i, name in enumerate(r.names):
        k = next(n for n, ln in enumerate(lines) if ln.startswith(f"VERTEX_SE3:QUAT {i} "))
        assert lines[k - 1] == f"# {name}"
    g = read_g2o(path)  # the reader skips the comments
    assert sorted(g.poses) == [0, 1, 2]
    for i in range(3):
        np.testing.assert_allclose(g.poses[i], r.poses[i], atol=1e-9)


def test_voxel_keys_pick_the_same_points_as_unique_rows():
    q = np.random.default_rng(0).integers(-50, 50, (5000, 3))
    _, want = np.unique(q, axis=0, return_index=True)
    _, got = np.unique(voxel_keys(q), return_index=True)
    np.testing.assert_array_equal(got, want)


def test_overview_is_a_png_without_matplotlib(file_result, tmp_path):
    # Drawn in a fresh interpreter to see what writing the outputs imports.
    pkl = tmp_path / "r.pkl"
    pkl.write_bytes(pickle.dumps(file_result))
    out = tmp_path / "out"
    code = (f"import pickle, sys; from mdgd_pyg.report import write_report; "
            f"write_report(pickle.load(open({str(pkl)!r}, 'rb')), {str(out)!r}); "
            f"print('matplotlib' in sys.modules)")
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(root)}, check=True)
    assert proc.stdout.strip() == "False"
    png = (out / "overview.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(merged_cloud(file_result)[0]) > 1000


def test_an_interrupted_write_leaves_the_previous_results_whole(file_result, tmp_path, monkeypatch):
    """The files are moved into place only when all are written: a failure while writing the last one leaves the
    earlier run's files as they were and no half-written folder behind."""
    from dataclasses import replace

    import mdgd_pyg.report_html as page
    from mdgd_pyg.errors import MdgdError

    result = file_result
    first = write_report(result, tmp_path, figure=False, html=False)
    before = {name: path.read_bytes() for name, path in first.items()}

    def broken(path, result):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(page, "write_html", broken)
    moved = result.poses.copy()
    moved[:, :3, 3] += 1.0
    result_moved = replace(result, poses=moved)
    with pytest.raises(MdgdError, match="cannot write the results"):
        write_report(result_moved, tmp_path, figure=False)
    assert {name: (tmp_path / name).read_bytes() for name in before} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before)
