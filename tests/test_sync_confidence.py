"""The learned synchroniser on graphs without confidences (mdgd_pyg.sync.confidence, ``mdgd sync --confidence``)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from mdgd_pyg.data import PoseGraph
from mdgd_pyg.data.pose_graph import EDGE_CONF_NAMES
from mdgd_pyg.errors import GraphError
from mdgd_pyg.geometry import geodesic_angle, make_se3, random_rotation, so3_exp
from mdgd_pyg.io.g2o import PoseGraphFile, write_g2o, write_toro
from mdgd_pyg.sync import build_problems, synchronize, synchronize_components
from mdgd_pyg.sync.confidence import (
    constant_edge_conf,
    edge_conf_from_info,
    information_score,
    reference_quantiles,
    soft_rank,
)
from mdgd_pyg.sync.learned import resolve_confidence

WEIGHTS = Path(__file__).resolve().parents[1] / "mdgd_pyg" / "weights" / "sync.pt"
needs_weights = pytest.mark.skipif(not WEIGHTS.exists(), reason="no shipped weights (mdgd_pyg/weights/sync.pt)")
O, ICR, IPR = (EDGE_CONF_NAMES.index(c) for c in ("overlap", "icr", "ipr"))


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """One torch thread (the shared ``one_thread`` fixture)."""


# ------------------------------------------------------------------------------------------------- the mapping
def test_soft_rank_is_a_mid_rank_with_soft_ties():
    assert np.allclose(soft_rank(np.zeros(7)), 0.5)  # equal information: everything in the middle
    far = np.log([1.0, 10.0, 100.0, 1000.0])  # every ratio >= 2: the ordinary mid-rank (k - 1/2) / E
    assert np.allclose(soft_rank(far), [0.125, 0.375, 0.625, 0.875])
    near = np.log(1.0 + 0.01 * np.arange(6))  # within 5 %: nearly ties
    assert np.abs(soft_rank(near) - 0.5).max() < 0.05
    minority = np.log(np.r_[np.full(18, 100.0), 1.0, 1.0])  # 2 of 20 edges with 100x less information
    q = soft_rank(minority)
    assert q[-1] == pytest.approx(0.05) and q[0] == pytest.approx(0.55)
    rng = np.random.default_rng(0)
    s = rng.normal(size=300) * 2.0
    q = soft_rank(s)
    o = np.argsort(s)
    assert np.all(np.diff(q[o]) >= 0) and np.all((q > 0) & (q < 1))
    # the O(E log E) prefix-sum form equals the pairwise definition
    d = np.log(2.0)
    pair = np.clip(0.5 + (s[:, None] - s[None, :]) / (2 * d), 0.0, 1.0).mean(1)
    assert np.allclose(q, pair, atol=1e-12)


def test_confidence_from_information_is_monotone_with_shape_e3():
    rng = np.random.default_rng(1)
    n_inl = rng.integers(3, 400, size=50).astype(float)
    info = n_inl[:, None, None] * np.eye(6)
    conf = edge_conf_from_info(info)
    assert conf.shape == (50, 3) and np.isfinite(conf).all()
    o = np.argsort(n_inl, kind="stable")
    assert np.all(np.diff(conf[o, O]) >= 0) and np.all(np.diff(conf[o, ICR]) >= 0)
    assert np.all(np.diff(conf[o, IPR]) <= 0)  # a high IPR marks a doubtful pair
    lo, hi = o[0], o[-1]
    assert conf[hi, O] > conf[lo, O] + 0.3 and conf[hi, ICR] > conf[lo, ICR] and conf[hi, IPR] < conf[lo, IPR]
    # the values stay in the range of the network's training inputs
    _, table = reference_quantiles()
    assert np.all(conf >= table.min(0) - 1e-12) and np.all(conf <= table.max(0) + 1e-12)
    # only the order and the ratios count: units / a common factor do not change anything
    assert np.allclose(edge_conf_from_info(1e3 * info), conf)
    # the score is the log geometric mean of SE-Sync's kappa and tau: n I_6 gives kappa = n / 2, tau = n
    assert np.allclose(information_score(info), 0.5 * (np.log(n_inl / 2) + np.log(n_inl)))


def test_more_translation_or_rotation_information_raises_the_confidence():
    base = np.tile(np.diag([10.0, 10, 10, 50, 50, 50]), (3, 1, 1))
    base[1, :3, :3] *= 8.0  # better translation
    base[2, 3:, 3:] *= 8.0  # better rotation
    conf = edge_conf_from_info(base)
    assert conf[1, O] > conf[0, O] and conf[2, O] > conf[0, O]
    assert conf[1, IPR] < conf[0, IPR] and conf[2, IPR] < conf[0, IPR]


def test_equal_information_gives_the_constant_and_bad_information_is_refused():
    info = np.tile(np.diag([4.0, 4, 4, 9, 9, 9]), (5, 1, 1))
    assert np.allclose(edge_conf_from_info(info), constant_edge_conf(5))
    med = reference_quantiles()[1][len(reference_quantiles()[0]) // 2]
    assert np.allclose(constant_edge_conf(2), med)  # q = 0.5 -> the training medians
    info[2, 3:, 3:] = 0.0
    with pytest.raises(GraphError, match="edge 2.*not positive definite"):
        edge_conf_from_info(info)


# ------------------------------------------------------------------------------------------------- the option
def _graph(n=8, info=True, conf=False):
    gen = torch.Generator().manual_seed(3)
    P = make_se3(random_rotation(n, gen), torch.randn(n, 3, generator=gen, dtype=torch.float64))
    ei = torch.tensor([[k for k in range(n)] * 2, [(k + 1) % n for k in range(n)] + [(k + 3) % n for k in range(n)]])
    rel = torch.linalg.inv(P[ei[1]]) @ P[ei[0]]
    g = PoseGraph.from_measurements(n, ei, rel, dtype=torch.float64)
    if info:
        g.edge_info = torch.arange(1, ei.shape[1] + 1, dtype=torch.float64)[:, None, None] * torch.eye(6)
    if conf:
        g.edge_conf = torch.full((ei.shape[1], 3), 0.3, dtype=torch.float64)
    return g


def test_confidence_option_resolution_and_errors():
    prob = build_problems(_graph())[0][0]
    assert resolve_confidence(prob, "auto") == "info"
    assert resolve_confidence(build_problems(_graph(conf=True))[0][0], "auto") == "given"
    assert resolve_confidence(build_problems(_graph(info=False))[0][0], "auto") == "constant"
    with pytest.raises(ValueError, match="confidence must be one of"):
        resolve_confidence(prob, "oracle")
    net = _tiny_net()
    with pytest.raises(GraphError, match="confidence='info'"):  # the default 'given' names the fallbacks
        synchronize(_graph(), "mdgd", model=net)
    with pytest.raises(GraphError, match="needs graph.edge_info"):
        synchronize(_graph(info=False), "mdgd", model=net, confidence="info")
    res = synchronize_components(_graph(), "mdgd", model=net, confidence="auto")
    assert res.info[0]["confidence"] == "info" and torch.isfinite(res.poses).all()
    P_info = res.poses
    P_const = synchronize(_graph(), "mdgd", model=net, confidence="constant")
    assert not torch.allclose(P_info, P_const)  # the network reads the derived confidences


def _tiny_net():
    from mdgd_pyg.nn import MotionSyncNet

    torch.manual_seed(0)
    return MotionSyncNet(dim=16, conf_dim=16, num_rounds=1).eval()


# ------------------------------------------------------------------------------------------------- a g2o file
def synthetic_file(n=16, seed=0, outlier_frac=0.15):
    """GT scan->world poses of a room-sized scene and a pose-graph file of them: two rings and chords, 1 deg /
    2 cm noise, ``outlier_frac`` gross outliers; information ``n_inliers * I`` with fewer inliers on outliers (the
    distributions overlap), as ``mdgd register`` writes its graph.g2o."""
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    P = make_se3(random_rotation(n, gen), torch.from_numpy(rng.uniform(-1.5, 1.5, (n, 3)))).numpy()
    pairs = {(a, (a + 1) % n) for a in range(n)} | {(a, (a + 2) % n) for a in range(n)}
    while len(pairs) < min(4 * n, n * (n - 1) // 2):
        a, b = sorted(rng.choice(n, 2, replace=False).tolist())
        if (b, a) not in pairs:
            pairs.add((a, b))
    edges, bad = [], []
    for a, b in sorted(pairs):
        out = rng.random() < outlier_frac
        rot_sd, t_sd = (1.0, 0.8) if out else (math.radians(1.0), 0.02)
        noise = make_se3(so3_exp(torch.from_numpy(rng.normal(size=3) * rot_sd)),
                         torch.from_numpy(rng.normal(size=3) * t_sd)).numpy()
        n_inl = rng.uniform(8, 30) if out else rng.uniform(25, 200)
        edges.append((a, b, np.linalg.inv(P[a]) @ P[b] @ noise, n_inl * np.eye(6)))  # T_ab = P_a^-1 P_b
        bad.append(out)
    return P, PoseGraphFile(edges=edges), np.array(bad)


def _pair_errors(Pe, P):
    a, b = np.triu_indices(len(P), 1)
    Te, Tg = np.linalg.inv(Pe[a]) @ Pe[b], np.linalg.inv(P[a]) @ P[b]
    return np.degrees(geodesic_angle(Te[:, :3, :3], Tg[:, :3, :3])), np.linalg.norm(Te[:, :3, 3] - Tg[:, :3, 3], axis=1)


def _cli_sync(path, out, *extra):
    from mdgd_pyg.cli import main
    from mdgd_pyg.io.poses import read_poses_json

    assert main(["sync", str(path), "--out", str(out), *extra]) == 0
    poses = read_poses_json(out / "poses.json")
    return np.stack([poses[k] for k in sorted(poses, key=int)])


@needs_weights
@pytest.mark.parametrize("seed, fmt", [(0, "g2o"), (2, "toro")])
def test_cli_mdgd_on_a_file_without_confidences(tmp_path, capsys, seed, fmt):
    P, gf, bad = synthetic_file(seed=seed)
    assert bad.sum() >= 5
    path = tmp_path / f"g.{fmt}"
    (write_g2o if fmt == "g2o" else write_toro)(path, gf)
    P_hr = _cli_sync(path, tmp_path / "hr", "--method", "hr-irls")
    P_md = _cli_sync(path, tmp_path / "md", "--method", "mdgd")  # --confidence auto -> info
    assert "confidences: info" in capsys.readouterr().out
    re_hr, te_hr = _pair_errors(P_hr, P)
    re_md, te_md = _pair_errors(P_md, P)
    assert re_md.max() < 5.0 and te_md.max() < 0.2  # every outlier left out
    assert np.median(re_md) < 1.5 * np.median(re_hr) + 0.25 and np.median(te_md) < 1.5 * np.median(te_hr) + 0.01


def test_cli_confidence_errors_are_one_line(tmp_path, capsys):
    from mdgd_pyg.cli import main

    _, gf, _ = synthetic_file(n=8, seed=1)
    write_g2o(tmp_path / "g.g2o", gf)
    assert main(["sync", str(tmp_path / "g.g2o"), "--method", "hr-irls", "--confidence", "info",
                 "--out", str(tmp_path / "a")]) == 2
    assert "--confidence is an option of --method mdgd" in capsys.readouterr().err
    assert main(["sync", str(tmp_path / "g.g2o"), "--method", "mdgd", "--confidence", "given",
                 "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "needs graph.edge_conf" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    (tmp_path / "2d.g2o").write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    assert main(["sync", str(tmp_path / "2d.g2o"), "--method", "mdgd", "--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err
    assert "2D pose graphs (VERTEX_SE2) are not supported" in err and len(err.strip().splitlines()) == 1
