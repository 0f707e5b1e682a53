"""End-to-end pipeline (register_scans) and its outputs (write_report).

Most tests use a procedural "box world" (a bumpy terrain with a few boxes, cut into overlapping scans under random
poses: built in milliseconds, registers in a few seconds). The demo scene and three real kitchen fragments are the
slow cases.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose, se3_apply, se3_inverse
from mdgd_pyg.metrics import relative_errors
from mdgd_pyg.pipeline import RegistrationResult, count_overlap_score, register_scans

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def fast(n: int = 3) -> dict:
    """Box-world settings for quick runs (sensor at each scan's origin)."""
    return dict(voxel_size=0.05, max_keypoints=1000, progress=False, viewpoints=[np.zeros(3)] * n)


def box_world(seed: int = 0, spacing: float = 0.02, size: float = 4.0) -> np.ndarray:
    """A bumpy terrain (random Gaussian hills and pits of 0.1-0.5 m) with a few boxes, ``(M, 3)`` points."""
    rng = np.random.default_rng(seed)
    g = np.mgrid[0:size:spacing, 0:size:spacing].reshape(2, -1).T
    g = g + rng.uniform(-spacing / 3, spacing / 3, g.shape)
    z = np.zeros(len(g))
    for _ in range(60):
        c, w, h = rng.uniform(0, size, 2), rng.uniform(0.1, 0.5), rng.uniform(-0.25, 0.25)
        z += h * np.exp(-((g - c) ** 2).sum(1) / (2 * w * w))
    pts = [np.c_[g, z]]
    for _ in range(6):
        c, s = rng.uniform(0.3, size - 0.3, 2), rng.uniform(0.15, 0.5, 3)
        m = int(6 * np.prod(s) ** (2 / 3) / spacing**2)
        u = rng.uniform(-0.5, 0.5, (m, 3))
        u[np.arange(m), rng.integers(0, 3, m)] = rng.choice([-0.5, 0.5], m)  # on a face
        pts.append(u * s + [c[0], c[1], s[2] / 2 + 0.3])
    return np.concatenate(pts)


def box_scans(seed: int = 0, centers=((1.3, 1.5), (2.0, 2.0), (2.7, 2.5)), radius: float = 1.3):
    """Overlapping discs of the box world, each in its own random frame with the sensor at its origin (pass
    ``viewpoints`` = origin to orient normals): ``(scans, gt_poses (N, 4, 4))``."""
    world = box_world(seed)
    rng = np.random.default_rng(seed + 1)
    R = random_rotation(len(centers), torch.Generator().manual_seed(seed)).numpy()
    scans, poses = [], []
    for k, c in enumerate(centers):
        sel = np.linalg.norm(world[:, :2] - np.asarray(c), axis=1) < radius
        P = make_se3(R[k], np.r_[c, 1.5] + rng.normal(0, 0.1, 3))  # the sensor: 1.5 m above the ground
        scans.append(se3_apply(se3_inverse(P), world[sel]) + rng.normal(0, 0.002, (int(sel.sum()), 3)))
        poses.append(P)
    return scans, np.stack(poses)


@pytest.fixture(scope="module")
def boxes():
    return box_scans()


@pytest.fixture(scope="module")
def box_result(boxes) -> RegistrationResult:
    scans, _ = boxes
    return register_scans(scans, **fast())


# ---------------------------------------------------------------------------------------------------------------
def test_count_overlap_score_ranks_and_is_symmetric():
    n_matches = np.array([[0, 100, 50], [100, 0, 80], [50, 80, 0]], float)
    consistency = np.array([[0, 40, 5], [40, 0, 30], [5, 30, 0]], float)
    o = count_overlap_score(n_matches, consistency, np.array([1000, 1000, 1000]))
    assert np.allclose(o, o.T) and np.all(np.diag(o) == 0)
    assert o[0, 1] == pytest.approx(1.0)  # the best pair on both statistics
    assert o[0, 2] < o[1, 2] < o[0, 1]
    assert np.all((o >= 0) & (o <= 1))
    # |C| is normalised by the smaller keypoint count: a small scan's matches weigh more
    o2 = count_overlap_score(n_matches, consistency, np.array([1000, 1000, 400]))
    assert o2[1, 2] / o2[0, 1] > o[1, 2] / o[0, 1]


def test_box_world_registers_accurately(box_result, boxes):
    _, gt = boxes
    r = box_result
    assert r.placed.all() and r.poses.shape == (3, 4, 4)
    re, te = relative_errors(r.poses, gt)
    assert np.all(re < 1.0), re
    assert np.all(te < 0.03), te


def test_result_records_are_consistent(box_result):
    r = box_result
    n = r.num_scans
    assert len(r.pairs) == n * (n - 1) // 2
    assert {(p.i, p.j) for p in r.pairs} == {(i, j) for i in range(n) for j in range(i + 1, n)}
    for p in r.pairs:
        assert (p.T_ij is not None) == (p.chosen or p.bridge)  # only chosen pairs were registered
        assert (p.flag == "") <= p.chosen
    used = {(p.i, p.j) for p in r.pairs if p.chosen and p.flag == ""}
    # every pose-graph edge is a used pair, carrying T_ts = P_t^-1 P_s measured by the pairwise stage
    for e, (s, t) in enumerate(r.edges.T.tolist()):
        assert (min(s, t), max(s, t)) in used
        rec = r.pair(s, t)
        T = rec.T_ij if s > t else se3_inverse(rec.T_ij)
        np.testing.assert_allclose(r.graph.rel_pose[e].numpy(), T, atol=1e-9)
    assert set(r.times) >= {"read", "features", "matching", "overlap", "graph", "pairwise", "init", "sync", "total"}
    assert float(r.graph.scale) == pytest.approx(r.scale) and r.scale > 0
    assert r.overlap.shape == (n, n) and np.allclose(r.overlap, r.overlap.T)


def test_each_pair_registered_once_and_only_top_k(monkeypatch, boxes):
    import mdgd_pyg.frontend.pairwise as pw

    calls = []
    real = pw.register_pair

    def counting(kp_a, kp_b, matches, voxel_size, **kw):
        calls.append((len(kp_a), len(kp_b), len(matches)))
        return real(kp_a, kp_b, matches, voxel_size, **kw)

    monkeypatch.setattr(pw, "register_pair", counting)
    scans, _ = boxes
    four = scans + [scans[1][::2]]  # 4 scans -> k_eff = 2, both directions of a pair are often chosen
    r = register_scans(four, k=1, bridge=False, icp=False, **fast(4))
    registered = [(p.i, p.j) for p in r.pairs if p.T_ij is not None]
    assert len(calls) == len(registered) == len(set(registered))
    assert len(registered) <= r.num_scans * 1  # k = 1: at most N registrations, not N(N-1)/2 = 6


def prefer_pair_0_2(seen: dict):
    """An overlap callable for 3 scans that ranks pair (0, 2) first (0.9, the rest 0.1) and records the stats."""

    def score(stats, feats):
        seen.update(stats)
        o = np.full((3, 3), 0.1)
        o[0, 2] = o[2, 0] = 0.9
        return o

    return score


def test_overlap_score_is_replaceable(boxes):
    scans, _ = boxes
    seen = {}
    r = register_scans(scans, overlap=prefer_pair_0_2(seen), k=1, icp=False, refine=0, **fast())
    assert r.pair(0, 2).chosen and r.overlap[0, 2] == pytest.approx(0.9)
    assert seen["match_stats"].shape == (3, 3, 8) and seen["n_matches"][0, 1] == r.pair(0, 1).n_matches


def test_learned_sync_reads_the_overlap_estimate_and_classical_the_ranking(boxes):
    """With sync="mdgd" the edge_conf overlap column is the OverlapNet's estimate (the network's training input)
    while the ranking still picks the pairs; a classical method keeps the ranking in edge_conf."""
    from mdgd_pyg.weights import predict_overlap

    scans, _ = boxes
    seen = {}
    for sync in ("mdgd", "hr-irls"):
        r = register_scans(scans, overlap=prefer_pair_0_2(seen), sync=sync, k=1, icp=False, refine=0, **fast())
        s, t = r.graph.edge_index
        col = r.graph.edge_conf[:, 0].numpy()
        assert r.pair(0, 2).chosen and r.overlap[0, 2] == pytest.approx(0.9)
        if sync == "mdgd":
            est = predict_overlap(seen)
            np.testing.assert_allclose(col, est[s.numpy(), t.numpy()], rtol=1e-6)
            assert not np.allclose(col, 0.9)
        else:
            np.testing.assert_allclose(col, r.overlap[s.numpy(), t.numpy()])


def test_full_graph_registers_every_pair(boxes):
    scans, gt = boxes
    r = register_scans(scans, graph="full", icp=False, **fast())
    assert all(p.chosen and p.T_ij is not None for p in r.pairs)
    assert r.edges.shape[1] == 2 * sum(p.flag == "" for p in r.pairs)  # both directions of each used pair
    re, _ = relative_errors(r.poses, gt)
    assert np.all(re < 2.0)


def test_pruned_graph_drops_a_misregistered_pair(monkeypatch, boxes):
    import mdgd_pyg.frontend.descriptors as fd
    import mdgd_pyg.frontend.pairwise as pw

    feats = []  # the pipeline's ScanFeatures, in scan order
    real_features, real_pair = fd.compute_features, pw.register_pair

    def remember(points, **kw):
        feats.append(real_features(points, **kw))
        return feats[-1]

    def spoil_0_2(kp_a, kp_b, matches, voxel_size, **kw):
        res = real_pair(kp_a, kp_b, matches, voxel_size, **kw)
        if kw["scan_a"] is feats[0] and kw["scan_b"] is feats[2]:
            res.T = res.T @ make_se3(np.eye(3), np.array([0.5, 0.0, 0.0]))  # 0.5 m off: the clouds disagree
        return res

    monkeypatch.setattr(fd, "compute_features", remember)
    monkeypatch.setattr(pw, "register_pair", spoil_0_2)
    scans, gt = boxes
    r = register_scans(scans, graph="pruned", refine=0, **fast())
    assert r.pair(0, 2).flag == "pruned" and r.pair(0, 2).residual > 2 * r.voxel_size
    assert r.pair(0, 1).flag == "" and r.pair(0, 1).residual < 2 * r.voxel_size
    assert r.placed.all()  # 0-1 and 1-2 still connect the scans
    re, _ = relative_errors(r.poses, gt)
    assert np.all(re < 1.0)


def test_write_report_files_round_trip(box_result, tmp_path):
    from mdgd_pyg.io.g2o import read_g2o
    from mdgd_pyg.io.logs import read_gt_log
    from mdgd_pyg.io.poses import read_poses_json
    from mdgd_pyg.io.scans import read_scan_data
    from mdgd_pyg.report import OUTPUT_FILES, write_report

    r = box_result
    files = write_report(r, tmp_path / "out")
    assert sorted(files) == sorted(OUTPUT_FILES)
    assert all(p.is_file() and p.stat().st_size > 0 for p in files.values())
    poses = read_poses_json(files["poses.json"])
    for i, name in enumerate(r.names):
        np.testing.assert_allclose(poses[name], r.poses[i], atol=1e-9)
    log = read_gt_log(files["poses.log"])
    assert sorted(log.pairs()) == [(0, 1), (0, 2), (1, 2)]
    for (i, j), T in log.matrices.items():
        np.testing.assert_allclose(T, relative_pose(r.poses[i], r.poses[j]), atol=1e-6)
    g = read_g2o(files["graph.g2o"])
    assert sorted(g.poses) == [0, 1, 2]
    assert len(g.edges) == sum(p.chosen and p.flag == "" for p in r.pairs)
    rep = json.loads(files["report.json"].read_text())
    assert len(rep["pairs"]) == 3 and rep["unplaced"] == []
    assert {"overlap", "icr", "ipr", "n_inliers", "chosen", "flag"} <= set(rep["pairs"][0])
    assert set(rep["times_s"]) >= {"features", "pairwise", "sync"}
    cloud = read_scan_data(files["merged.ply"])
    assert len(cloud) > 1000 and cloud.colors is not None
    assert len(np.unique(np.round(cloud.colors, 3), axis=0)) == 3  # one colour per scan
    assert files["overview.png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_demo_scene_end_to_end():
    from mdgd_pyg.synth import demo_scene

    scene = demo_scene(0)
    r = register_scans(scene.scans, voxel_size=scene.voxel_size, max_keypoints=2000, progress=False,
                       viewpoints=[np.zeros(3)] * scene.n_scans)
    assert r.placed.all()
    n_registered = sum(p.T_ij is not None for p in r.pairs)
    assert n_registered < len(r.pairs)  # sparse: fewer registrations than pairs
    re, te = relative_errors(r.poses, scene.gt_poses)
    assert np.median(re) < 1.0 and np.mean(re < 5.0) == 1.0, re
    assert np.mean(te < 4 * scene.voxel_size) == 1.0, te


def test_normals_face_each_scan_origin_by_default(boxes, box_result):
    scans, _ = boxes
    settings = {k: v for k, v in fast().items() if k != "viewpoints"}
    r = register_scans(scans, **settings)  # viewpoints="origin" by default = explicit zeros (box_result)
    assert np.allclose(r.poses, box_result.poses)
    with pytest.raises(ValueError, match="viewpoints"):
        register_scans(scans, viewpoints="camera", **settings)


@pytest.mark.slow
def test_default_settings_register_a_room_with_look_alike_walls():
    """Synthetic room 424242 has similar furniture on opposite walls. With unoriented normals (viewpoints=None)
    the 180-degree-flipped matches won every pair across the room and 53 % of the pairs came out wrong
    (2026-12-16); the default orients normals toward each scan's origin, the sensor."""
    from mdgd_pyg.synth import generate_scene

    scene = generate_scene("room", 424242)
    r = register_scans(scene.scans, progress=False)
    assert r.placed.all()
    re, te = relative_errors(r.poses, scene.gt_poses)
    assert np.all(re < 2.0) and np.all(te < 5 * scene.voxel_size), (re, te)


@pytest.mark.slow
def test_three_kitchen_fragments():
    from mdgd_pyg.datasets import load_kitchen_fragments

    if not (DATA / "3dmatch_redkitchen_frag0-5").is_dir():
        pytest.skip(f"real data not found at {DATA}")
    kf = load_kitchen_fragments(DATA / "3dmatch_redkitchen_frag0-5")
    r = register_scans(kf.paths[:3], voxel_size=0.05, max_keypoints=2000, progress=False,
                       viewpoints=[np.zeros(3)] * 3)
    assert r.names == ["cloud_bin_0.ply", "cloud_bin_1.ply", "cloud_bin_2.ply"] and r.placed.all()
    re, te = relative_errors(r.poses, kf.gt_poses[:3])
    # The kitchen GT itself is good to about 1 deg / 4 cm (docs/method.md §14.9).
    assert np.all(re < 3.0) and np.all(te < 0.1), (re, te)


def test_register_scans_is_exported_at_the_top_level():
    import mdgd_pyg
    from mdgd_pyg.pipeline import RegistrationResult, register_scans

    assert mdgd_pyg.register_scans is register_scans and mdgd_pyg.RegistrationResult is RegistrationResult
    with pytest.raises(AttributeError):
        mdgd_pyg.no_such_name  # noqa: B018


@pytest.mark.slow
@pytest.mark.parametrize("free_space, flag", [(0.0, "unverified link"), ("auto", "free-space conflict")])
def test_two_unrelated_objects_in_one_call_stay_apart(free_space, flag):
    """Generated objects 101 and 103 (10 scans each) in one call: four chance alignments between them (10-20
    inliers, as many as the weakest right pairs) joined them into one frame before verify_links (2026-12-18).
    Without the free-space test verify_links leaves them out; with it (``"auto"``, on for these sensor-frame scans)
    the test itself rejects every one of them (violations 0.09-0.36)."""
    from mdgd_pyg.synth import generate_scene

    sets = [generate_scene("object", s, n_scans=10) for s in (101, 103)]
    r = register_scans([x for s in sets for x in s.scans], progress=False, fine="off", free_space=free_space)
    which = np.repeat([0, 1], 10)
    assert not any(which[p.i] != which[p.j] for p in r.pairs if p.flag == "")
    assert any(p.flag == flag and which[p.i] != which[p.j] for p in r.pairs)
    assert r.placed.all() and len(np.unique(r.component)) == 2
    for k, s in enumerate(sets):  # each object still registered within itself (fine="off": about a degree)
        re, _ = relative_errors(r.poses[which == k], s.gt_poses)
        assert np.all(re < 5.0), re
