"""Loaders of the real-data suite (``benchmarks/bench_real.py``): the 20 kitchen fragments and the BALM LiDAR
sequence, checked against their ground-truth files in ../shared/data (skipped when it is absent)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from mdgd_pyg.datasets import (
    DataNotFoundError,
    load_kitchen_fragments,
    load_kitchen_scene,
    load_lidar_sequence,
)
from mdgd_pyg.errors import FormatError
from mdgd_pyg.geometry import geodesic_angle, relative_pose, se3_apply
from mdgd_pyg.io.scans import read_scan
from mdgd_pyg.metrics import registration_recall

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
KITCHEN_DIRS = ("3dmatch_redkitchen_frag0-5", "3dmatch_redkitchen_frag6-19_fused", "3dmatch_benchmark_gt")
needs_kitchen = pytest.mark.skipif(
    not all((DATA / d).is_dir() for d in KITCHEN_DIRS), reason=f"kitchen fragments / 3DMatch GT not found in {DATA}"
)
LIDAR = DATA / "balm_lidar_scans0-88"
needs_lidar = pytest.mark.skipif(not LIDAR.is_dir(), reason=f"BALM LiDAR scans not found at {LIDAR}")


@pytest.fixture(scope="module")
def kitchen():
    return load_kitchen_scene(DATA)


@needs_kitchen
def test_kitchen_scene_files_and_pair_counts(kitchen):
    assert [p.name for p in kitchen.paths] == [f"cloud_bin_{k}.ply" for k in range(20)]
    assert [p.parent.name for p in kitchen.paths[5:7]] == ["PointCloud", "3dmatch_redkitchen_frag6-19_fused"]
    assert all(p.is_file() for p in kitchen.paths) and kitchen.names[7] == "cloud_bin_7"
    # the data README: 122 3DMatch and 42 3DLoMatch gt.log pairs among the first 20 fragments
    assert [len(kitchen.logs[b]) for b in ("3DMatch", "3DLoMatch")] == [122, 42]
    for b in ("3DMatch", "3DLoMatch"):
        assert set(kitchen.infos[b].matrices) == set(kitchen.logs[b].matrices)
        assert kitchen.logs[b].num_fragments == 20 and max(max(k) for k in kitchen.logs[b].pairs()) == 19
    O = kitchen.gt_overlap
    assert O.shape == (20, 20) and np.array_equal(O, O.T) and not np.diag(O).any()
    assert all(O[k] > 0.3 for k in kitchen.logs["3DMatch"].pairs())
    assert all(0.1 <= O[k] <= 0.3 for k in kitchen.logs["3DLoMatch"].pairs())


@needs_kitchen
def test_kitchen_scene_poses_agree_with_every_log_pair(kitchen):
    P = kitchen.gt_poses
    assert P.shape == (20, 4, 4) and np.isfinite(P).all()
    np.testing.assert_allclose(P[0], np.eye(4), atol=1e-12)
    for b in ("3DMatch", "3DLoMatch"):
        ij = np.array(kitchen.logs[b].pairs())
        T_log = np.stack(list(kitchen.logs[b].matrices.values()))
        T = relative_pose(P[ij[:, 0]], P[ij[:, 1]])
        assert np.degrees(geodesic_angle(T[:, :3, :3], T_log[:, :3, :3])).max() < 0.01
        assert np.linalg.norm(T[:, :3, 3] - T_log[:, :3, 3], axis=1).max() < 1e-3
        r = registration_recall(P, kitchen.logs[b], kitchen.infos[b])
        assert r.recall == 1.0 and r.n_pairs == (103 if b == "3DMatch" else 42)
    # fragments 0-5 as the six-fragment loader has them
    np.testing.assert_allclose(P[:6], load_kitchen_fragments(DATA / KITCHEN_DIRS[0]).gt_poses, atol=1e-5)
    six = load_kitchen_scene(DATA, n=6)
    assert len(six.paths) == 6 and six.gt_overlap.shape == (6, 6)
    assert all(max(k) < 6 for b in six.logs for k in six.logs[b].pairs())
    np.testing.assert_allclose(six.gt_poses, P[:6])


@needs_kitchen
def test_kitchen_scene_rejects_disagreeing_poses_txt(tmp_path):
    """A poses.txt off by 1 deg about one fragment must not pass the check against the benchmark logs."""
    for d in (KITCHEN_DIRS[0], KITCHEN_DIRS[2]):
        (tmp_path / d).symlink_to(DATA / d, target_is_directory=True)
    fused = tmp_path / KITCHEN_DIRS[1]
    fused.mkdir()
    for p in (DATA / KITCHEN_DIRS[1]).glob("cloud_bin_*.ply"):
        (fused / p.name).symlink_to(p)
    lines = (DATA / KITCHEN_DIRS[1] / "poses.txt").read_text().splitlines()
    shutil.copy(DATA / KITCHEN_DIRS[1] / "poses.txt", fused / "poses.txt")
    assert load_kitchen_scene(tmp_path, n=8).gt_poses.shape == (8, 4, 4)  # the copy loads
    k = next(b for b in range(0, len(lines), 5) if lines[b].strip() == "7")
    M = np.array([[float(v) for v in ln.split()] for ln in lines[k + 1 : k + 5]])
    c, s = np.cos(np.radians(1.0)), np.sin(np.radians(1.0))
    M = M @ np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    lines[k + 1 : k + 5] = [" ".join(f"{v:.9f}" for v in row) for row in M]
    (fused / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match="disagrees"):
        load_kitchen_scene(tmp_path, n=8)
    assert len(load_kitchen_scene(tmp_path, n=6).paths) == 6  # fragments 0-5 do not read it
    (fused / "cloud_bin_9.ply").unlink()
    with pytest.raises(DataNotFoundError, match="cloud_bin_9"):
        load_kitchen_scene(tmp_path, n=10)
    with pytest.raises(DataNotFoundError):
        load_kitchen_scene(tmp_path / "absent")
    with pytest.raises(ValueError):
        load_kitchen_scene(tmp_path, n=21)


@needs_lidar
def test_lidar_sequence_order_and_pose_blocks():
    s = load_lidar_sequence(LIDAR)
    assert s.names == [f"full{k}" for k in range(0, 88, 3)] and len(s.paths) == 30
    assert [p.name for p in s.paths[:5]] == ["full0.pcd", "full3.pcd", "full6.pcd", "full9.pcd", "full12.pcd"]
    rows = [ln.rstrip(",").split(",") for ln in (LIDAR / "alidarPose.csv").read_text().split()]
    for idx, k in ((1, 3), (29, 87)):  # block K (lines 4K .. 4K+3) belongs to scan K, not block idx
        expected = np.array(rows[4 * k : 4 * k + 4], dtype=float)
        np.testing.assert_allclose(s.gt_poses[idx, :3], expected[:3])
        assert s.timestamps[idx] == expected[3, 3]
    np.testing.assert_array_equal(s.gt_poses[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (30, 4)))
    R = s.gt_poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (30, 3, 3)), atol=1e-4)
    assert np.all(np.diff(s.timestamps) > 0)


@needs_lidar
def test_lidar_poses_line_scans_up():
    """Scans 45 and 48 (1.2 m apart) line up at their blocks 45 / 48, not at the blocks of their list index."""
    s = load_lidar_sequence(LIDAR)
    i, j = s.names.index("full45"), s.names.index("full48")
    a, b = read_scan(s.paths[i])[::5], read_scan(s.paths[j])[::5]

    def median_gap(Pa, Pb):
        return np.median(cKDTree(se3_apply(Pa, a)).query(se3_apply(Pb, b))[0])

    good = median_gap(s.gt_poses[i], s.gt_poses[j])
    assert good < 0.15
    rows = [ln.rstrip(",").split(",") for ln in (LIDAR / "alidarPose.csv").read_text().split()]
    blocks = np.array(rows, dtype=float).reshape(-1, 4, 4)
    blocks[:, 3] = (0.0, 0.0, 0.0, 1.0)
    np.testing.assert_allclose(blocks[[45, 48]], s.gt_poses[[i, j]])
    assert median_gap(blocks[i], blocks[j]) > 3 * good  # blocks 15 and 16: misaligned
