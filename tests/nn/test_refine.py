import math

import torch

from mdgd_pyg.geometry import geodesic_angle, project_to_so3, random_rotation, so3_exp
from mdgd_pyg.nn import refine_rotations, refine_translations


def problem(n=7, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(n, generator=g, dtype=dtype)
    t = torch.randn(n, 3, generator=g, dtype=dtype) * 2
    ring = torch.arange(n)
    s = torch.cat((ring, ring, torch.randint(0, n, (n,), generator=g)))
    tt = torch.cat(((ring + 1) % n, (ring + 3) % n, torch.randint(0, n, (n,), generator=g)))
    keep = s != tt
    ei = torch.stack((s[keep], tt[keep]))
    # Exact relative translations of T_ts = P_t^{-1} P_s: t_ts = R_t^T (t_s - t_t).
    rel = (R[ei[1]].transpose(-1, -2) @ (t[ei[0]] - t[ei[1]])[..., None]).squeeze(-1)
    w = torch.rand(ei.size(1), generator=g, dtype=dtype) + 0.1
    return R, t, ei, rel, w, g


def test_recovers_exact_translations():
    R, t, ei, rel, w, g = problem()
    coarse = t + 0.5 * torch.randn(t.shape, generator=g, dtype=t.dtype)
    out = refine_translations(R, coarse, ei, rel, w, ridge=0.0)
    # Gauge: the correction has zero mean, so the result is t shifted by the mean coarse error.
    torch.testing.assert_close(out, t + (coarse - t).mean(0), atol=1e-9, rtol=0)
    out_ridge = refine_translations(R, coarse, ei, rel, w)
    torch.testing.assert_close(out_ridge, out, atol=1e-5, rtol=0)


def test_exact_coarse_is_a_fixed_point_and_float32_works():
    R, t, ei, rel, w, _ = problem(dtype=torch.float32)
    torch.testing.assert_close(refine_translations(R, t + 1.5, ei, rel, w), t + 1.5, atol=1e-4, rtol=0)


def test_weights_matter_with_inconsistent_measurements():
    R, t, ei, rel, w, g = problem()
    bad = rel.clone()
    bad[0] += 3.0
    w_down = w.clone()
    w_down[0] = 1e-6
    err_down = (refine_translations(R, t, ei, bad, w_down) - t).abs().max()
    err_equal = (refine_translations(R, t, ei, bad, torch.ones_like(w)) - t).abs().max()
    assert err_down < 1e-4 < err_equal


def test_batch_equals_separate_solves_and_isolated_nodes_keep_coarse():
    parts = [problem(n, seed=n) for n in (5, 9, 6)]
    coarse = [p[1] + 0.3 for p in parts]
    singles = [refine_translations(p[0], c, p[2], p[3], p[4]) for p, c in zip(parts, coarse, strict=True)]
    offsets = [0, 5, 14]
    R = torch.cat([p[0] for p in parts] + [random_rotation(1, dtype=torch.float64)])
    tc = torch.cat(coarse + [torch.full((1, 3), 7.0, dtype=torch.float64)])  # node 20: a graph of its own
    ei = torch.cat([p[2] + o for p, o in zip(parts, offsets, strict=True)], 1)
    rel = torch.cat([p[3] for p in parts])
    w = torch.cat([p[4] for p in parts])
    batch = torch.tensor([0] * 5 + [1] * 9 + [2] * 6 + [3])
    out = refine_translations(R, tc, ei, rel, w, batch)
    torch.testing.assert_close(out[:20], torch.cat(singles), atol=1e-9, rtol=0)
    torch.testing.assert_close(out[20], tc[20])


def test_disconnected_graph_solves_each_component():
    R1, t1, e1, r1, w1, _ = problem(5, seed=1)
    R2, t2, e2, r2, w2, _ = problem(4, seed=2)
    R, t = torch.cat((R1, R2)), torch.cat((t1, t2))
    ei, rel, w = torch.cat((e1, e2 + 5), 1), torch.cat((r1, r2)), torch.cat((w1, w2))
    out = refine_translations(R, t + torch.linspace(0, 1, 27, dtype=t.dtype).view(9, 3), ei, rel, w)
    assert torch.isfinite(out).all()
    for sl in (slice(0, 5), slice(5, 9)):
        d = out[sl] - t[sl]
        torch.testing.assert_close(d - d.mean(0), torch.zeros_like(d), atol=1e-4, rtol=0)


def test_gradients_reach_weights_and_coarse_translations():
    R, t, ei, rel, w, g = problem(5)
    rel = rel + 0.1 * torch.randn(rel.shape, generator=g, dtype=rel.dtype)
    coarse = (t + 0.2).requires_grad_()
    w = w.requires_grad_()
    assert torch.autograd.gradcheck(lambda c, ww: refine_translations(R, c, ei, rel, ww), (coarse, w))


# ----------------------------------------------------------------------------------------------- rotations
def rotation_problem(n=7, seed=0, dtype=torch.float64, start_deg=15.0):
    R, _, ei, _, w, g = problem(n, seed, dtype)
    rel = R[ei[1]].transpose(-1, -2) @ R[ei[0]]  # exact R_ts = R_t^T R_s
    start = so3_exp(math.radians(start_deg) / math.sqrt(3) * torch.randn(n, 3, generator=g, dtype=dtype)) @ R
    return R, start, ei, rel, w, g


def aligned_error_deg(R, R_ref):
    """Max angle after removing the global rotation (the refinement's gauge is the mean update, not a node)."""
    G = project_to_so3((R_ref @ R.transpose(-1, -2)).sum(0))
    return torch.rad2deg(geodesic_angle(G @ R, R_ref)).max()


def test_rotation_refinement_converges_from_a_perturbed_start():
    R, start, ei, rel, w, _ = rotation_problem()
    assert aligned_error_deg(start, R) > 5
    errs = [aligned_error_deg(refine_rotations(start, ei, rel, w, iters=k), R) for k in (1, 3, 6)]
    assert errs[0] < 3 and errs[1] < 1e-3 and errs[2] < 1e-8  # Gauss-Newton: quadratic convergence
    assert torch.equal(refine_rotations(start, ei, rel, w, iters=0), start)


def test_rotation_refinement_weights_decide_an_outlier():
    R, start, ei, rel, w, _ = rotation_problem(n=8, seed=3)
    bad = rel.clone()
    bad[0] = so3_exp(torch.tensor([0.0, 2.0, 0.0], dtype=bad.dtype)) @ bad[0]  # a 115 deg outlier
    w_down = w.clone()
    w_down[0] = 1e-9
    assert aligned_error_deg(refine_rotations(start, ei, bad, w_down, iters=6), R) < 1e-4
    assert aligned_error_deg(refine_rotations(start, ei, bad, torch.ones_like(w), iters=6), R) > 1.0


def test_rotation_refinement_is_equivariant_and_batches():
    parts = [rotation_problem(n, seed=n) for n in (5, 9)]
    singles = [refine_rotations(p[1], p[2], p[3], p[4]) for p in parts]
    G = random_rotation(1, dtype=torch.float64)[0]
    torch.testing.assert_close(refine_rotations(G @ parts[0][1], *parts[0][2:5]), G @ singles[0], atol=1e-9, rtol=0)
    out = refine_rotations(torch.cat([p[1] for p in parts]), torch.cat((parts[0][2], parts[1][2] + 5), 1),
                           torch.cat([p[3] for p in parts]), torch.cat([p[4] for p in parts]),
                           torch.tensor([0] * 5 + [1] * 9))
    torch.testing.assert_close(out, torch.cat(singles), atol=1e-9, rtol=0)


def test_rotation_refinement_gradients_finite_at_a_consistent_start():
    R, _, ei, rel, w, _ = rotation_problem(n=5)
    w = w.requires_grad_()
    start = R.clone().requires_grad_()  # every residual is exactly the identity
    refine_rotations(start, ei, rel, w).sum().backward()
    assert torch.isfinite(w.grad).all() and torch.isfinite(start.grad).all()
    R, start, ei, rel, w, g = rotation_problem(n=5)
    rel = so3_exp(0.05 * torch.randn(rel.shape[0], 3, generator=g, dtype=rel.dtype)) @ rel
    w = w.requires_grad_()
    assert torch.autograd.gradcheck(lambda ww: refine_rotations(start, ei, rel, ww), (w,))
