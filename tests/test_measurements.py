"""Simulated pairwise measurement model."""

import numpy as np
import pytest
import torch

from mdgd_pyg.geometry import make_se3, random_rotation, relative_pose
from mdgd_pyg.graph import full_pairs
from mdgd_pyg.sim import (
    MeasurementParams,
    pair_errors,
    simulate_measurements,
    simulate_sigma,
    success_probability,
)


def _scene(n=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    poses = make_se3(random_rotation(n, g), torch.randn(n, 3, generator=g, dtype=torch.float64))
    rng = np.random.default_rng(seed)
    o = rng.uniform(0, 0.8, (n, n))
    o = np.triu(o, 1) + np.triu(o, 1).T
    return poses, full_pairs(n), o


def test_noise_free_is_exact():
    poses, pairs, o = _scene()
    sim = simulate_measurements(poses, pairs, o, np.random.default_rng(1), MeasurementParams.noise_free())
    gt = relative_pose(poses[pairs[0]], poses[pairs[1]])
    assert torch.allclose(sim.rel_pose, gt, atol=1e-12)
    assert not sim.is_outlier.any()
    assert sim.edge_conf.shape == (pairs.shape[1], 3)


def test_seed_fixes_everything():
    poses, pairs, o = _scene()
    a = simulate_measurements(poses, pairs, o, np.random.default_rng(5))
    b = simulate_measurements(poses, pairs, o, np.random.default_rng(5))
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)


def test_outliers_fall_with_overlap_and_confidences_correlate():
    n = 40
    poses, pairs, _ = _scene(n)
    rng = np.random.default_rng(0)
    o = rng.uniform(0, 0.6, (n, n))
    o = np.triu(o, 1) + np.triu(o, 1).T
    sim = simulate_measurements(poses, pairs, o, np.random.default_rng(2))
    ov = torch.from_numpy(o[pairs[0], pairs[1]])
    out = sim.is_outlier
    assert out[ov < 0.05].float().mean() > 0.8
    assert out[ov > 0.35].float().mean() < 0.2
    # confidences are informative: higher on successes
    for col in (0, 1):
        assert sim.edge_conf[~out, col].mean() > sim.edge_conf[out, col].mean()
    assert sim.n_inliers[~out].float().median() > 3 * sim.n_inliers[out].float().median()
    assert sim.edge_conf[out, 2].mean() > sim.edge_conf[~out, 2].mean()  # IPR higher on failures
    assert ((sim.edge_conf >= 0) & (sim.edge_conf <= 1)).all()
    # inlier noise at the configured scale, outliers beyond what registration recall accepts
    theta, dt = pair_errors(sim.rel_pose, poses, pairs)
    p = MeasurementParams()
    assert np.degrees(theta[~out].median().item()) < 4 * p.rot_noise_deg
    wrong = (theta > np.radians(5)) | (dt > 0.2)
    assert wrong[out].float().mean() > 0.8 and wrong[~out].float().mean() < 0.05
    sigma = simulate_sigma(sim.rel_pose, poses, pairs, o, np.random.default_rng(3))
    assert (sigma[~out & (ov > 0.3)] < 0.05).float().mean() > 0.8
    assert (sigma[out] < 0.05).float().mean() < 0.25
    big = (theta > np.radians(20)) | (dt > 0.5)
    assert (sigma[big] < 0.05).float().mean() < 0.05


def test_success_curve():
    p = MeasurementParams()
    s = success_probability(np.array([0.0, p.o_mid, 1.0]), p)
    assert s[0] < 0.05 and s[1] == pytest.approx(p.p_max / 2) and s[2] == pytest.approx(p.p_max, abs=1e-6)


def test_unreached_node_is_refused():
    poses, pairs, o = _scene(4)
    poses = poses.clone()
    poses[2] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        simulate_measurements(poses, pairs, o, np.random.default_rng(0))


def test_consistent_outliers_agree_on_one_wrong_pose():
    """With consistent_outliers = 1, the failed pairs blamed on a scan all imply the same wrong pose of it."""
    n = 20
    poses, pairs, o = _scene(n, seed=4)
    o = o * 0.3  # low overlap: many failures
    params = MeasurementParams(consistent_outliers=1.0)
    sim = simulate_measurements(poses, pairs, o, np.random.default_rng(0), params)
    implied: dict[int, list[torch.Tensor]] = {k: [] for k in range(n)}
    for p in torch.nonzero(sim.is_outlier).flatten().tolist():
        i, j = pairs[:, p].tolist()
        T = sim.rel_pose[p]
        implied[j].append(poses[i] @ T)  # pose of j if j is to blame (P_i T'_ij)
        implied[i].append(poses[j] @ torch.linalg.inv(T))  # pose of i if i is to blame
    agreeing = 0
    for k, cands in implied.items():
        for a in range(len(cands)):
            for b in range(a + 1, len(cands)):
                if torch.allclose(cands[a], cands[b], atol=1e-9):
                    assert not torch.allclose(cands[a], poses[k], atol=1e-3)  # a wrong pose
                    agreeing += 1
    assert agreeing >= 5


def test_heteroscedastic_variant_scales_inlier_noise_with_overlap():
    """noise_overlap_exp > 0: low-overlap inliers are noisier than high-overlap ones; 0 is the default model."""
    n = 40
    poses, pairs, o = _scene(n, seed=3)
    base = MeasurementParams(outliers=False)
    het = base.replace(noise_overlap_exp=1.1)
    a = simulate_measurements(poses, pairs, o, np.random.default_rng(2), base)
    b = simulate_measurements(poses, pairs, o, np.random.default_rng(2), het)
    c = simulate_measurements(poses, pairs, o, np.random.default_rng(2), base.replace(noise_overlap_exp=0.0))
    assert torch.equal(a.rel_pose, c.rel_pose)
    ov = o[pairs[0].numpy(), pairs[1].numpy()]
    ea, _ = pair_errors(a.rel_pose, poses, pairs)
    eb, _ = pair_errors(b.rel_pose, poses, pairs)
    ea, eb = np.asarray(ea), np.asarray(eb)
    low, high = ov < 0.2, ov > 0.6
    assert np.median(eb[low]) > 2 * np.median(ea[low])  # factor (0.1 / 0.5)^-1.1 ~ 5.9 at o = 0.1
    assert np.median(eb[high]) < np.median(ea[high])
