"""Classical synchronisation (mdgd_pyg.sync): exactness, robustness, conventions, components, registry."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch

from mdgd_pyg.data import PoseGraph
from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import geodesic_angle, make_se3, random_rotation, relative_pose, so3_exp
from mdgd_pyg.sync import (
    METHODS,
    SyncOutput,
    register_method,
    se_sync_weights,
    synchronize,
    synchronize_components,
)
from mdgd_pyg.sync.translation import translation_ls

HAVE_GTSAM = importlib.util.find_spec("gtsam") is not None
BUILTIN = ["spectral", "eig-se3", "rotavg", "l1-irls", "hr-irls", "hara", "gtsam"]
ROBUST = ["rotavg", "l1-irls", "hr-irls", "hara", "gtsam"]


def _skip_gtsam(method):
    if method == "gtsam" and not HAVE_GTSAM:
        pytest.skip("gtsam not installed (pip install mdgd-pyg[baselines])")


def random_graph(n=20, deg=8, outlier_frac=0.0, noise_deg=0.0, noise_t=0.0, seed=0):
    """A well-connected random graph; edge s -> t carries T_ts = P_t^-1 P_s. Returns (graph, gt poses, outlier mask)."""
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    P = make_se3(random_rotation(n, gen), 2.0 * torch.randn(n, 3, generator=gen, dtype=torch.float64))
    # Two rings (strides 1 and 2, degree 4 everywhere once deg >= 4) plus random chords.
    pairs = {(a, (a + k) % n) for a in range(n) for k in ((1, 2) if deg >= 4 else (1,))}
    while len(pairs) < n * deg // 2:
        a, b = rng.choice(n, 2, replace=False)
        if (b, a) not in pairs:
            pairs.add((int(a), int(b)))
    ei = np.array(sorted(pairs)).T
    rel = relative_pose(P[ei[1]], P[ei[0]]).numpy()
    E = rel.shape[0]
    if noise_deg:
        rel[:, :3, :3] = so3_exp(rng.normal(size=(E, 3)) * math.radians(noise_deg)) @ rel[:, :3, :3]
    if noise_t:
        rel[:, :3, 3] += rng.normal(size=(E, 3)) * noise_t
    corrupt = rng.random(E) < outlier_frac
    nb = int(corrupt.sum())
    rel[corrupt, :3, :3] = random_rotation(nb, gen).numpy()
    rel[corrupt, :3, 3] = 2.0 * rng.normal(size=(nb, 3))
    # A random rotation can land near the true one: outliers are the measurements that are really off.
    gt_rel = relative_pose(P[ei[1]], P[ei[0]]).numpy()
    bad = corrupt & (np.degrees(geodesic_angle(gt_rel[:, :3, :3], rel[:, :3, :3])) > 10.0)
    return PoseGraph.from_measurements(n, ei, rel, dtype=torch.float64), P, bad


def pair_errors(P_est, P_gt):
    """Rotation (deg) and translation errors of all relative poses."""
    a, b = np.triu_indices(P_gt.shape[0], 1)
    Te, Tg = relative_pose(P_est[a], P_est[b]), relative_pose(P_gt[a], P_gt[b])
    re = torch.rad2deg(geodesic_angle(Te[:, :3, :3], Tg[:, :3, :3]))
    te = (Te[:, :3, 3] - Tg[:, :3, 3]).norm(dim=-1)
    return re.numpy(), te.numpy()


def test_all_builtin_methods_registered():
    assert set(BUILTIN) <= set(METHODS)


@pytest.mark.parametrize("method", BUILTIN)
def test_noise_free_graph_is_recovered_exactly(method):
    _skip_gtsam(method)
    G, P, _ = random_graph(n=12, deg=6, seed=1)
    out = synchronize(G, method)
    assert out.shape == (12, 4, 4) and out.dtype == torch.float64
    assert torch.allclose(out[0], torch.eye(4, dtype=torch.float64), atol=1e-12)  # gauge: node 0
    re, te = pair_errors(out, P)
    assert re.max() < 1e-6 and te.max() < 1e-8


# Three scans, hand-built: P1 = [Rz(90) | (1, 0, 0)], P2 = [I | (0, 2, 0)], P0 = I.
RZ90 = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
RZM90 = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
T_01 = [[*RZ90[0], 1.0], [*RZ90[1], 0.0], [*RZ90[2], 0.0], [0, 0, 0, 1]]  # P0^-1 P1: edge 1 -> 0
T_12 = [[*RZM90[0], 2.0], [*RZM90[1], 1.0], [*RZM90[2], 0.0], [0, 0, 0, 1]]  # P1^-1 P2 = [Rz(-90) | Rz(-90)(-1, 2, 0)]
T_20 = [[1, 0, 0, 0.0], [0, 1, 0, -2.0], [0, 0, 1, 0.0], [0, 0, 0, 1]]  # P2^-1 P0: edge 0 -> 2


@pytest.mark.parametrize("method", BUILTIN)
def test_three_scans_hand_checked(method):
    _skip_gtsam(method)
    G = PoseGraph.from_measurements(3, [[1, 2, 0], [0, 1, 2]], [T_01, T_12, T_20], dtype=torch.float64)
    P = synchronize(G, method)
    expect1 = torch.tensor(T_01, dtype=torch.float64)
    expect2 = torch.tensor([[1, 0, 0, 0], [0, 1, 0, 2.0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(P[0], torch.eye(4, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(P[1], expect1, atol=1e-9)
    assert torch.allclose(P[2], expect2, atol=1e-9)


def test_translation_ls_weighted_average_by_hand():
    # Two parallel measurements of t_1 - t_0 (R = I): 1 and 3 along x with weights 3 and 1 -> 1.5.
    i, j = np.array([0, 0]), np.array([1, 1])
    t = translation_ls(2, i, j, np.tile(np.eye(3), (2, 1, 1)), np.array([[1.0, 0, 0], [3.0, 0, 0]]),
                       np.array([3.0, 1.0]))
    assert np.allclose(t, [[0, 0, 0], [1.5, 0, 0]])


@pytest.mark.parametrize("method", ROBUST)
def test_robust_methods_tolerate_20_percent_outliers(method):
    _skip_gtsam(method)
    G, P, bad = random_graph(n=20, deg=8, outlier_frac=0.2, noise_deg=0.2, noise_t=0.005, seed=9)
    assert 0.1 < bad.mean() < 0.3 and bad.any()
    re, te = pair_errors(synchronize(G, method), P)
    assert np.median(re) < 1.0
    assert np.median(te) < 0.1  # translations are ~2 m


@pytest.mark.parametrize("method", ["spectral", "eig-se3"])
def test_non_robust_methods_low_noise(method):
    G, P, _ = random_graph(n=20, deg=8, noise_deg=0.5, noise_t=0.01, seed=4)
    re, te = pair_errors(synchronize(G, method), P)
    assert np.median(re) < 1.0 and np.median(te) < 0.1


def test_non_robust_spectral_is_hurt_by_outliers():
    # Guards the robustness test above: the outlier set is hard enough to break a plain least-squares method.
    G, P, _ = random_graph(n=20, deg=8, outlier_frac=0.2, noise_deg=0.2, noise_t=0.005, seed=9)
    re, _ = pair_errors(synchronize(G, "spectral"), P)
    assert np.median(re) > 2.0


def test_hr_irls_weights_reject_outliers():
    G, _, bad = random_graph(n=20, deg=8, outlier_frac=0.2, noise_deg=0.2, seed=9)
    res = synchronize_components(G, "hr-irls")
    w = res.edge_weight.numpy()
    assert w[bad].max() < 1e-3 * np.median(w[~bad])


@pytest.mark.parametrize("method", ["spectral", "eig-se3", "hr-irls"])
def test_sparse_eigensolver_matches_dense(method):
    G, P, _ = random_graph(n=30, deg=6, noise_deg=0.3, noise_t=0.01, seed=5)
    opts = {"iters": 5} if method == "hr-irls" else {}
    dense = synchronize(G, method, dense_max=1000, **opts)
    sparse = synchronize(G, method, dense_max=0, **opts)
    assert torch.allclose(dense, sparse, atol=1e-6)


@pytest.mark.parametrize("method", ["spectral", "rotavg", "hr-irls", "hara"])
def test_disconnected_graph_solved_per_component(method):
    G1, P1, _ = random_graph(n=8, deg=4, seed=6)
    G2, P2, _ = random_graph(n=7, deg=4, seed=7)
    n = 8 + 7 + 1  # node 15 is isolated
    ei = torch.cat((G1.edge_index, G2.edge_index + 8), 1)
    G = PoseGraph.from_measurements(n, ei, torch.cat((G1.rel_pose, G2.rel_pose)), dtype=torch.float64)
    res = synchronize_components(G, method)
    assert res.component.tolist() == [0] * 8 + [1] * 7 + [2]
    assert res.roots.tolist() == [0, 8, 15]
    eye = torch.eye(4, dtype=torch.float64)
    for r in (0, 8, 15):
        assert torch.allclose(res.poses[r], eye, atol=1e-9)
    assert pair_errors(res.poses[:8], P1)[0].max() < 1e-6
    assert pair_errors(res.poses[8:15], P2)[0].max() < 1e-6


def test_graph_root_sets_the_gauge():
    G, P, _ = random_graph(n=10, deg=4, seed=8)
    G.root = torch.tensor([3])
    out = synchronize(G, "spectral")
    assert torch.allclose(out[3], torch.eye(4, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(out, relative_pose(P[3], P), atol=1e-8)


def test_edge_weight_downweights_a_bad_edge():
    G, P, _ = random_graph(n=10, deg=4, seed=9)
    rel = G.rel_pose.clone()
    rel[0, :3, :3] = so3_exp(torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)) @ rel[0, :3, :3]
    G.rel_pose = rel
    plain = pair_errors(synchronize(G, "spectral"), P)[0].max()
    G.edge_weight = torch.ones(G.num_edges, dtype=torch.float64)
    G.edge_weight[0] = 1e-8
    weighted = pair_errors(synchronize(G, "spectral"), P)[0].max()
    assert plain > 1.0 and weighted < 1e-3


def test_reverse_edges_do_not_change_the_rotations():
    # T_st = T_ts^-1 adds the same rotation term; the translation terms agree only where R_s = R_t R_ts exactly.
    G, P, _ = random_graph(n=10, deg=4, noise_deg=0.5, seed=10)
    one = synchronize(G, "spectral")
    both = synchronize(G.with_reverse_edges(), "spectral")
    assert torch.allclose(one[:, :3, :3], both[:, :3, :3], atol=1e-8)
    assert torch.allclose(one[:, :3, 3], both[:, :3, 3], atol=0.2)


def test_register_method_and_unknown_method():
    @register_method("_test_identity")
    def _identity(prob, **opts):
        return SyncOutput(np.tile(np.eye(4), (prob.n, 1, 1)))

    try:
        G, _, _ = random_graph(n=5, deg=2, seed=11)
        assert torch.equal(synchronize(G, "_test_identity"), torch.eye(4, dtype=torch.float64).repeat(5, 1, 1))
    finally:
        METHODS.pop("_test_identity")
    with pytest.raises(GraphError, match="unknown synchronisation method"):
        synchronize(G, "no-such-method")


def test_non_finite_measurement_is_a_graph_error():
    G, _, _ = random_graph(n=5, deg=2, seed=12)
    G.rel_pose[1, 0, 3] = float("nan")
    with pytest.raises(GraphError, match="edge 1"):
        synchronize(G, "spectral")


@pytest.mark.skipif(not HAVE_GTSAM, reason="gtsam not installed")
def test_gtsam_from_init_pose_and_gnc():
    G, P, _ = random_graph(n=15, deg=6, outlier_frac=0.15, noise_deg=0.2, noise_t=0.005, seed=13)
    G.init_pose = P.clone()
    for loss in ("cauchy", "gnc"):
        re, _ = pair_errors(synchronize(G, "gtsam", loss=loss), P)
        assert np.median(re) < 1.0


def test_se_sync_weights():
    info = np.diag([10.0, 10, 10, 100, 100, 100])[None]
    kappa, tau = se_sync_weights(info)
    assert np.allclose(tau, 10.0) and np.allclose(kappa, 50.0)


def _run_cli(argv):
    import argparse

    from mdgd_pyg.commands import sync as sync_cmd

    parser = argparse.ArgumentParser()
    sync_cmd.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.run(args)


def test_cli_sync_saved_pose_graph(tmp_path):
    from mdgd_pyg.io.g2o import read_g2o
    from mdgd_pyg.io.poses import read_poses_json

    G, P, _ = random_graph(n=8, deg=4, seed=14)
    torch.save(G, tmp_path / "g.pt")
    assert _run_cli(["sync", str(tmp_path / "g.pt"), "--method", "spectral", "--out", str(tmp_path / "o")]) == 0
    poses = read_poses_json(tmp_path / "o" / "poses.json")
    est = torch.from_numpy(np.stack([poses[str(k)] for k in range(8)]))
    assert pair_errors(est, P)[0].max() < 1e-6
    back = read_g2o(tmp_path / "o" / "graph.g2o")
    assert len(back.edges) == G.num_edges and sorted(back.poses) == list(range(8))
    # g2o edge "i j T_ij" holds the PoseGraph edge j -> i: T_ij = P_i^-1 P_j of the written vertices.
    i, j, T, _ = back.edges[0]
    assert np.allclose(np.linalg.inv(back.poses[i]) @ back.poses[j], T, atol=1e-6)


def test_cli_sync_errors_are_mdgd_errors(tmp_path):
    from mdgd_pyg.errors import MdgdError

    with pytest.raises(MdgdError, match="no such pose-graph file"):
        _run_cli(["sync", str(tmp_path / "missing.g2o"), "--out", str(tmp_path / "o")])
    G, _, _ = random_graph(n=5, deg=2, seed=15)
    torch.save(G, tmp_path / "g.pt")
    with pytest.raises(MdgdError, match="does not take that option"):
        _run_cli(["sync", str(tmp_path / "g.pt"), "--method", "spectral", "--opt", "bogus=1", "--out",
                  str(tmp_path / "o")])


def test_hara_single_rotation_average_ignores_a_minority():
    from mdgd_pyg.sync.hara import chordal_l1_pick

    gen = torch.Generator().manual_seed(16)
    good = random_rotation(1, gen).numpy()[0]
    Rs = np.concatenate((np.repeat(good[None], 3, 0), random_rotation(2, gen).numpy()))
    assert np.allclose(chordal_l1_pick(Rs[::-1].copy()), good)


def test_gtsam_missing_gives_install_hint(monkeypatch):
    import sys

    from mdgd_pyg.errors import MdgdError

    monkeypatch.setitem(sys.modules, "gtsam", None)  # makes `import gtsam` raise ImportError
    G, _, _ = random_graph(n=5, deg=2, seed=17)
    with pytest.raises(MdgdError, match=r"pip install mdgd-pyg\[baselines\]"):
        synchronize(G, "gtsam")


def test_robust_translation_option_rejects_translation_outliers():
    G, P, _ = random_graph(n=20, deg=8, seed=18)
    rel = G.rel_pose.clone()
    rel[::7, :3, 3] += 3.0  # wrong translations, right rotations: only the translation step can reject them
    G.rel_pose = rel
    plain = np.median(pair_errors(synchronize(G, "spectral"), P)[1])
    robust = np.median(pair_errors(synchronize(G, "spectral", robust_translation=10, translation_scale=0.1), P)[1])
    assert plain > 0.1 and robust < 1e-3
