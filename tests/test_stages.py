"""The pipeline as stages: one graph builder for the pipeline, the training cache and the benchmarks; jobs that run
on any executor; the config; Open3D point clouds in and out."""

from __future__ import annotations

import pickle
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import torch
from test_pipeline import box_scans

from mdgd_pyg.config import PipelineConfig
from mdgd_pyg.pipeline import register_scans

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

FAST = dict(voxel_size=0.05, max_keypoints=1000, progress=False)


@pytest.fixture(scope="module")
def object_scene():
    from mdgd_pyg.synth import generate_scene

    return generate_scene("object", 3, n_scans=6)


def _same_graph(a, b) -> None:
    assert torch.equal(a.edge_index, b.edge_index)
    assert torch.allclose(a.rel_pose, b.rel_pose, atol=1e-12, rtol=0)
    for name in ("edge_conf", "edge_weight", "scale", "init_pose"):
        assert torch.allclose(getattr(a, name), getattr(b, name), atol=1e-12, rtol=0), name
    assert int(a.root) == int(b.root) and torch.equal(a.tree_parent, b.tree_parent)


@pytest.mark.slow
def test_pipeline_training_cache_and_benchmark_build_identical_graphs(object_scene, one_thread):
    """The same scans and settings through register_scans, the training cache (graph_from_cache) and the
    benchmark's synth_graph give the same pose graph: statistics, pairs, edges, measurements, weights, scale, tree."""
    from bench_learned import synth_graph

    from mdgd_pyg.train.augment import graph_from_cache
    from mdgd_pyg.train.cache import build_scene_cache

    scene = object_scene
    config = PipelineConfig(voxel_size=scene.voxel_size, max_keypoints=800, k=3, sync="hr-irls", refine=0,
                            progress=False)
    res = register_scans(scene.scans, config)
    assert res.placed.all() and not any(p.bridge for p in res.pairs)  # one component: no bridge pairs
    cache = build_scene_cache(scene, config)
    from mdgd_pyg.graph.scores import count_overlap_score, symmetric_score

    stats = cache.stats()
    score = symmetric_score(count_overlap_score(stats.n_matches, stats.consistency, stats.n_keypoints))
    assert np.array_equal(score, res.overlap)  # the cache's statistics are the pipeline's
    for p in res.pairs:
        if p.T_ij is not None:  # the cache registered every pair exactly as the pipeline did its chosen ones
            assert np.array_equal(cache.rel_pose[p.i, p.j], p.T_ij) and cache.n_inliers[p.i, p.j] == p.n_inliers
    _same_graph(res.graph, graph_from_cache(cache, score, k=3, min_nodes=2))
    bench = synth_graph(cache, score, "sparse")
    bench.edge_weight = bench.prior_weight
    _same_graph(res.graph, bench)


def test_process_pool_executor_gives_the_same_poses(one_thread):
    """The per-scan and per-pair jobs are picklable and pure: a process pool reproduces the in-process run."""
    import multiprocessing as mp

    scans, _ = box_scans()
    serial = register_scans(scans, **FAST)
    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        pooled = register_scans(scans, executor=pool, **FAST)
    assert np.abs(serial.poses - pooled.poses).max() < 1e-9
    assert [p.flag for p in serial.pairs] == [p.flag for p in pooled.pairs]


def test_jobs_are_picklable_and_restore_thread_settings():
    import open3d as o3d

    from mdgd_pyg.frontend.jobs import features_job, match_job

    scans, _ = box_scans()
    before = (torch.get_num_threads(), o3d.utility.get_max_threads())
    f0 = features_job(scans[0], 0.05, 500, 0, np.zeros(3), None, 1)
    f1 = features_job(scans[1], 0.05, 500, 1, np.zeros(3), None, 1)
    m = match_job(f0, f1, 0.05, threads=1)
    assert (torch.get_num_threads(), o3d.utility.get_max_threads()) == before
    again = pickle.loads(pickle.dumps(m))
    assert np.array_equal(again.matches.idx_a, m.matches.idx_a) and again.clique_size == m.clique_size > 10


def _thread_settings_job(k: int):
    """A job that asks for one thread itself, as the pipeline's jobs do, and reports what it ran with."""
    import open3d as o3d

    from mdgd_pyg.frontend.jobs import limit_threads

    with limit_threads(1):
        return k * k, torch.get_num_threads(), o3d.utility.get_max_threads()


def test_map_jobs_on_threads_keeps_order_and_thread_settings():
    """Without an executor, ``threads > 1`` runs the jobs on threads of this process: the results in order, each job
    with one torch and one Open3D thread, and the process's own settings as they were afterwards (set once for
    the map, not toggled by each job under the others)."""
    import open3d as o3d

    from mdgd_pyg.frontend.jobs import limit_threads
    from mdgd_pyg.frontend.stages import map_jobs

    items = [(k,) for k in range(40)]
    with limit_threads(2):
        before = (torch.get_num_threads(), o3d.utility.get_max_threads())
        pooled = map_jobs(_thread_settings_job, items, threads=2)
        after = (torch.get_num_threads(), o3d.utility.get_max_threads())
        serial = map_jobs(_thread_settings_job, items)
    assert before == after == (2, 2)
    assert [r[0] for r in pooled] == [r[0] for r in serial] == [k * k for k in range(40)]
    assert {r[1:] for r in pooled} == {(1, 1)}


def test_map_jobs_on_threads_trims_the_heap_as_it_goes(monkeypatch):
    """A long map on threads gives the heap back every ``TRIM_EVERY`` jobs, as one run job by job does, not only at
    its end (matching a folder's thousand pairs here would otherwise keep their freed score blocks resident)."""
    from mdgd_pyg.frontend import jobmap

    calls = []
    monkeypatch.setattr(jobmap, "release_memory", lambda: calls.append(1))
    items = [(k,) for k in range(3 * jobmap.TRIM_EVERY)]
    for threads in (1, 2):
        calls.clear()
        assert [r[0] for r in jobmap.map_jobs(_thread_settings_job, items, threads=threads)] == [k * k for k in
                                                                                                 range(len(items))]
        assert len(calls) == 3 + 1, threads  # every TRIM_EVERY jobs, and at the end


def test_threads_in_this_process_give_the_executors_poses(one_thread):
    """The jobs run on two threads here (the default without an executor) and one after another (one job thread)
    give the same poses and pairs."""
    scans, _ = box_scans()
    threaded = register_scans(scans, **FAST)
    serial = register_scans(scans, feature_threads=1, **FAST)
    assert np.abs(threaded.poses - serial.poses).max() < 1e-9
    assert [(p.flag, p.n_inliers) for p in threaded.pairs] == [(p.flag, p.n_inliers) for p in serial.pairs]


def test_config_overrides_and_unknown_settings():
    c = PipelineConfig()
    assert c.replace(k=4).k == 4 and c.k == 10
    with pytest.raises(TypeError, match="no_such"):
        c.replace(no_such=1)
    with pytest.raises(ValueError, match="graph"):
        PipelineConfig(graph="dense")
    scans, _ = box_scans()
    res = register_scans(scans, PipelineConfig(graph="full", **FAST), refine=0)
    assert res.config.graph == "full" and res.config.refine == 0 and "refine" not in res.times
    assert res.config.as_dict()["voxel_size"] == 0.05


def test_open3d_clouds_in_and_an_open3d_pose_graph_out():
    """Legacy and tensor PointClouds register like arrays; the result converts to Open3D's PoseGraph (node poses
    scan->world, edge s->t carrying T_ts) and to world-frame clouds."""
    import open3d as o3d

    from mdgd_pyg.geometry import se3_inverse

    scans, gt = box_scans()
    legacy = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s)) for s in scans[:2]]
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(scans[2].astype(np.float32)))
    res = register_scans([*legacy, tensor], **FAST)
    ref = register_scans([scans[0], scans[1], scans[2].astype(np.float32)], **FAST)
    assert res.names == ["scan_0", "scan_1", "scan_2"] and res.placed.all()
    assert np.abs(res.poses - ref.poses).max() < 1e-9
    pg = res.to_open3d_pose_graph()
    assert len(pg.nodes) == 3 and len(pg.edges) >= 2
    for e in pg.edges:
        T = np.asarray(se3_inverse(res.poses[e.target_node_id])) @ res.poses[e.source_node_id]
        assert np.abs(T - np.asarray(e.transformation)).max() < 0.05  # synchronised vs measured
    clouds = res.transformed_clouds()
    assert len(clouds) == 3 and np.allclose(np.asarray(clouds[1].points)[:5],
                                            res.points[1][:5] @ res.poses[1][:3, :3].T + res.poses[1][:3, 3])


def test_open3d_cloud_normals_are_used():
    """A cloud's own normals replace the estimated ones: flipped signs are re-oriented toward the scan's origin, so
    registration is unchanged, and a cloud with wrong (constant) normals gives different features."""
    import open3d as o3d

    from mdgd_pyg.pipeline.inputs import read_inputs

    scans, _ = box_scans()
    clouds = []
    for s in scans:
        c = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s))
        c.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
        c.normals = o3d.utility.Vector3dVector(-np.asarray(c.normals))  # facing away: the pipeline re-orients
        clouds.append(c)
    inputs = read_inputs(clouds, None, "skip")
    assert all(n is not None and n.shape == p.shape for n, p in zip(inputs.normals, inputs.sources, strict=True))
    res = register_scans(clouds, **FAST)
    ref = register_scans(scans, **FAST)
    assert res.placed.all()
    from mdgd_pyg.metrics import relative_errors

    re, te = relative_errors(res.poses, ref.poses)
    assert np.all(re < 1.0) and np.all(te < 0.05)
    flat = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scans[0]))
    flat.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (len(scans[0]), 1)))
    f_own = read_inputs([flat, scans[1]], None, "skip")
    assert np.allclose(f_own.normals[0], [0, 0, 1]) and f_own.normals[1] is None
    from mdgd_pyg.frontend.jobs import features_job

    given = features_job(f_own.sources[0], 0.05, 500, 0, np.zeros(3), f_own.normals[0])
    estimated = features_job(f_own.sources[0], 0.05, 500, 0, np.zeros(3), None)
    assert np.allclose(np.abs(given.normals[:, 2]), 1.0) and not np.allclose(np.abs(estimated.normals[:, 2]), 1.0)
    assert np.abs(given.descriptors - estimated.descriptors).max() > 0.1


def test_files_are_read_where_the_work_runs(tmp_path, one_thread, monkeypatch):
    """A file input is kept as its path and digest (the main process holds no raw cloud), with its own voxel size
    and spacing measured, unless the set is small and read here (then its points are kept); registering the files
    either way gives the poses of registering the same points as arrays."""
    from mdgd_pyg.frontend.descriptors import voxel_and_spacing
    from mdgd_pyg.io.sources import ScanFile, content_digest
    from mdgd_pyg.pipeline import inputs as read_stage
    from mdgd_pyg.pipeline.inputs import read_inputs

    scans, _ = box_scans()
    paths = []
    for k, s in enumerate(scans):
        paths.append(tmp_path / f"s{k}.npy")
        np.save(paths[-1], s)
    small = read_inputs(paths, None, "skip")  # a few hundred kB read in this process: the points are kept
    assert all(isinstance(s, np.ndarray) and np.array_equal(s, p) for s, p in zip(small.sources, scans, strict=True))
    kept = register_scans(paths, voxel_size=None, max_keypoints=1000, progress=False)
    monkeypatch.setattr(read_stage, "KEEP_FILE_BYTES", sum(p.stat().st_size for p in paths) - 1)
    inputs = read_inputs(paths, None, "skip")
    assert all(isinstance(s, ScanFile) for s in inputs.sources)
    assert [s.n_points for s in inputs.sources] == [len(s) for s in scans]
    assert inputs.digests == [content_digest(s) for s in scans]
    assert np.allclose([inputs.voxels[0], inputs.spacings[0]], voxel_and_spacing(scans[0]), rtol=0, atol=0)
    from_files = register_scans(paths, voxel_size=None, max_keypoints=1000, progress=False)
    from_arrays = register_scans(scans, voxel_size=None, max_keypoints=1000, progress=False)
    assert from_files.voxel_size == from_arrays.voxel_size == kept.voxel_size
    assert np.abs(from_files.poses - from_arrays.poses).max() < 1e-9
    assert np.abs(kept.poses - from_arrays.poses).max() < 1e-9


def test_a_file_changed_during_the_run_is_named_and_the_others_go_on(tmp_path, monkeypatch):
    """A file rewritten between the read stage and a job that reads it again fails that scan by name (its features
    are not computed from points the read stage never checked); the other scans' features are computed."""
    from mdgd_pyg.errors import ScanReadError
    from mdgd_pyg.frontend.stages import compute_scene_features
    from mdgd_pyg.pipeline import inputs as read_stage
    from mdgd_pyg.pipeline.inputs import read_inputs

    monkeypatch.setattr(read_stage, "KEEP_FILE_BYTES", 0)  # files kept as paths: the jobs read them again
    scans, _ = box_scans()
    paths = []
    for k, s in enumerate(scans[:3]):
        paths.append(tmp_path / f"s{k}.npy")
        np.save(paths[-1], s)
    inputs = read_inputs(paths, None, "skip")
    np.save(paths[1], scans[1] + 0.01)  # same size, other values
    with pytest.raises(ScanReadError, match="s1.npy: the file changed"):
        inputs.sources[1].load()
    scene = compute_scene_features(inputs.sources, PipelineConfig(**FAST), digests=inputs.digests)
    assert scene.kept == [0, 2]
    assert len(scene.failed) == 1 and scene.failed[0][0] == 1 and "s1.npy" in str(scene.failed[0][1])


def _random_poses(n, seed):
    from mdgd_pyg.geometry import random_rotation

    g = torch.Generator().manual_seed(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = random_rotation(n, g).numpy()
    P[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=torch.float64).numpy()
    return P


def _links_case(link_poses):
    """Six scans, groups {0, 1, 2} and {3, 4, 5} joined by strong pairs (100 inliers) at random poses, plus weak
    pairs ``(i, j): T_ij`` (12 inliers) given by ``link_poses(P)`` from the true poses ``P``."""
    from mdgd_pyg.frontend.jobs import PairRegistration
    from mdgd_pyg.geometry import se3_inverse
    from mdgd_pyg.pipeline.stages import RegisteredPairs

    P = _random_poses(6, 3)
    strong = [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5)]
    regs = {p: PairRegistration(se3_inverse(P[p[0]]) @ P[p[1]], 0.5, 0.5, 100, True) for p in strong}
    for p, T in link_poses(P).items():
        regs[p] = PairRegistration(T, 0.05, 0.5, 12, True)
    return RegisteredPairs(regs, {p: "" for p in regs}), sorted(regs)


def test_a_lone_weak_link_between_groups_is_left_out_and_two_agreeing_ones_are_kept():
    from mdgd_pyg.config import PipelineConfig
    from mdgd_pyg.geometry import se3_inverse
    from mdgd_pyg.pipeline.stages import verify_links

    cfg = PipelineConfig()
    true = lambda P, i, j: se3_inverse(P[i]) @ P[j]  # noqa: E731
    wrong = _random_poses(2, 9)
    # two weak pairs that agree (the true poses): both kept
    reg, chosen = _links_case(lambda P: {(2, 3): true(P, 2, 3), (0, 5): true(P, 0, 5)})
    out = verify_links(6, reg, chosen, cfg, 0.05)
    assert out.flags[(2, 3)] == out.flags[(0, 5)] == ""
    # two chance alignments that disagree: both left out, the strong pairs untouched
    reg, chosen = _links_case(lambda P: {(2, 3): wrong[0], (0, 5): wrong[1]})
    out = verify_links(6, reg, chosen, cfg, 0.05)
    assert out.flags[(2, 3)] == out.flags[(0, 5)] == "unverified link"
    assert all(out.flags[p] == "" for p in [(0, 1), (1, 2), (0, 2), (3, 4), (4, 5)])
    # one true and one wrong: neither is confirmed by a second
    reg, chosen = _links_case(lambda P: {(2, 3): true(P, 2, 3), (0, 5): wrong[1]})
    assert set(verify_links(6, reg, chosen, cfg, 0.05).flags.values()) == {"", "unverified link"}
    # three weak pairs, two agreeing: those two kept, the odd one out left out
    reg, chosen = _links_case(lambda P: {(2, 3): true(P, 2, 3), (0, 5): true(P, 0, 5), (1, 4): wrong[0]})
    out = verify_links(6, reg, chosen, cfg, 0.05)
    assert (out.flags[(2, 3)], out.flags[(0, 5)], out.flags[(1, 4)]) == ("", "", "unverified link")
    # weak pairs that attach a group of fewer than LINK_MIN_GROUP scans are kept as they are
    reg, chosen = _links_case(lambda P: {(2, 3): wrong[0]})
    reg.registrations[(4, 5)] = reg.registrations[(4, 5)].__class__(reg.registrations[(4, 5)].T, 0.5, 0.5, 12, True)
    out = verify_links(6, reg, chosen, cfg, 0.05)  # groups {0, 1, 2}, {3, 4}, {5}
    assert out.flags[(4, 5)] == out.flags[(2, 3)] == ""


def test_group_resolutions_are_the_medians_of_each_groups_scans():
    from mdgd_pyg.pipeline.stages import group_resolutions

    component = np.array([0, 0, 0, 1, 1, 2])
    placed = np.array([True] * 5 + [False])
    voxels = [1.0, 2.0, 3.0, 10.0, np.nan, 99.0]
    spacings = [0.1, 0.2, 0.3, 1.0, np.nan, 9.9]
    assert group_resolutions(component, placed, voxels, spacings) == {0: (2.0, 0.2), 1: (10.0, 1.0)}
    assert group_resolutions(np.zeros(6, dtype=np.int64), placed, voxels, spacings) is None  # one group
    assert group_resolutions(component, placed, [1.0, 2.0, 3.0, np.nan, np.nan, 9.0], spacings) is None
    assert group_resolutions(component, placed, voxels, spacings, fixed=(5.0, 0.5)) == {0: (5.0, 0.5), 1: (5.0, 0.5)}
    assert group_resolutions(component, placed, voxels, spacings, fixed=(5.0, None)) is None
