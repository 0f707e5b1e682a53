"""The learned camera-rotation synchroniser ``mdgd-rot``: its data, features, network, method and training."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mdgd_pyg.geometry import (
    geodesic_angle,
    matrix_to_quaternion,
    quaternion_multiply,
    quaternion_to_matrix,
    random_rotation,
)
from mdgd_pyg.metrics import rotation_errors_aligned
from mdgd_pyg.sim.neurora import neurora_pose_graph
from mdgd_pyg.sim.view_graph import sfm_settings, sfm_view_graph
from mdgd_pyg.sync.cycles import cycle_features


def _lib(g):
    """Library measurements ``(i, j, R_ij)`` and scan -> world GT of a RotationGraph (``RR = R_b R_a^T``)."""
    return g.ij[:, 1], g.ij[:, 0], g.RR, g.R_gt.transpose(0, 2, 1)


def test_the_view_graph_has_the_asked_density_outliers_and_noise():
    g = sfm_view_graph(np.random.default_rng(3), 200, 0.2, outlier=0.35, sigma_deg=3.0, arc_deg=180.0)
    pairs = 200 * 199 / 2
    assert 0.18 < g.ij.shape[0] / pairs < 0.25
    assert abs((~g.inlier).mean() - 0.35) < 0.01
    i, j, R, P = _lib(g)
    err = np.degrees(geodesic_angle(P[i].transpose(0, 2, 1) @ P[j], R))
    assert np.median(err[g.inlier]) < 4.0 and np.median(err[~g.inlier]) > 40.0
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    A = sp.coo_matrix((np.ones(i.size), (i, j)), shape=(200, 200))
    assert connected_components(A, directed=False)[0] == 1
    st = sfm_settings(np.random.default_rng(0), (100, 1000), max_edges=10_000)
    assert st["density"] * st["n"] * (st["n"] - 1) / 2 <= 10_000 + 1e-6
    assert 0.3 <= st["outlier"] <= 0.4 and 2 <= st["sigma_deg"] <= 5


def test_cycle_features_tell_inliers_from_outliers():
    g = sfm_view_graph(np.random.default_rng(1), 150, 0.3, outlier=0.35, sigma_deg=2.0)
    i, j, R, _ = _lib(g)
    f = cycle_features(g.n, i, j, R)
    assert f.shape == (i.size, 5) and f.dtype == np.float32
    assert np.median(f[g.inlier, 1]) < 5.0 < 30.0 < np.median(f[~g.inlier, 1])  # min triangle error
    assert np.mean(f[g.inlier, 4]) > 3 * np.mean(f[~g.inlier, 4])  # share of closed triangles
    # Noise-free and outlier-free: every found triangle closes.
    clean = sfm_view_graph(np.random.default_rng(1), 80, 0.3, outlier=0.0, sigma_deg=0.0)
    ci, cj, cR, _ = _lib(clean)
    fc = cycle_features(clean.n, ci, cj, cR)
    found = fc[:, 0] > 0
    assert found.mean() > 0.9 and np.all(fc[found, 3] < 1e-3) and np.all(fc[found, 4] == 1.0)


def _inputs(g, R0):
    from mdgd_pyg.sync.learned_rot import rotation_inputs

    i, j, R, _ = _lib(g)
    return rotation_inputs(g.n, i, j, R, R0)


def test_the_network_is_gauge_equivariant_and_keeps_a_consistent_solution():
    from mdgd_pyg.nn import RotationSyncNet

    torch.manual_seed(0)
    net = RotationSyncNet().eval()
    g = sfm_view_graph(np.random.default_rng(2), 60, 0.3, outlier=0.3, sigma_deg=3.0)
    R0 = np.asarray(random_rotation(g.n).numpy())
    x = _inputs(g, R0)
    G = matrix_to_quaternion(random_rotation(1))[0].float()
    with torch.no_grad():
        q, w = net(*x.args())
        qg, _ = net(quaternion_multiply(G.expand_as(x.q0), x.q0), *x.args()[1:])
    assert len(w) == net.rounds and all(((v > 0) & (v < 1)).all() for v in w)
    assert torch.allclose(q.norm(dim=-1), torch.ones(g.n), atol=1e-5)
    d = (quaternion_multiply(G.expand_as(q), q) * qg).sum(-1).abs()
    assert (d > 1 - 1e-5).all()
    # The exact solution of a noise-free, outlier-free graph is a fixed point of the update.
    clean = sfm_view_graph(np.random.default_rng(2), 60, 0.3, outlier=0.0, sigma_deg=0.0)
    _, _, _, P = _lib(clean)
    xc = _inputs(clean, P)
    with torch.no_grad():
        qc, _ = net(*xc.args())
    err = rotation_errors_aligned(np.asarray(quaternion_to_matrix(qc.double()).numpy()), P, align="l1")
    assert np.nanmax(err) < 0.05


def test_mdgd_rot_with_the_shipped_weights_improves_on_its_initialisation():
    from mdgd_pyg.sync import METHODS, synchronize

    assert "mdgd-rot" in METHODS
    g = sfm_view_graph(np.random.default_rng(7), 150, 0.3, outlier=0.35, sigma_deg=3.0)
    pg = neurora_pose_graph(g)
    gt = pg.gt_pose.numpy()
    errs = {}
    for m in ("l1-irls", "mdgd-rot"):
        P = synchronize(pg, m).numpy()
        e = rotation_errors_aligned(P, gt, align="l1")
        errs[m] = (np.nanmean(e), np.nanmedian(e))
    assert errs["mdgd-rot"][1] < 0.9 * errs["l1-irls"][1], errs
    assert errs["mdgd-rot"][0] < errs["l1-irls"][0], errs
    with pytest.raises(ValueError, match="init must be one of"):
        synchronize(pg, "mdgd-rot", init="nope")


def test_training_writes_loadable_weights_with_provenance(tmp_path):
    from mdgd_pyg.nn import RotationSyncNet
    from mdgd_pyg.train.rot import RotTrainConfig, train_rot_net
    from mdgd_pyg.weights import load_rot_net

    cfg = RotTrainConfig(minutes=5, max_steps=30, pool=3, val=1, n_min=40, n_max=60, val_every=15)
    train_rot_net(cfg, tmp_path, log=lambda m: None)
    prov = json.loads((tmp_path / "rot_provenance.json").read_text())
    assert prov["steps"] == 30 and len(prov["curve"]) == 2 and prov["config"]["pool"] == 3
    net = load_rot_net(tmp_path / "rot.pt")
    assert not net.training and net.rounds == RotationSyncNet().rounds
