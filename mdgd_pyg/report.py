r"""Write a :class:`~mdgd_pyg.pipeline.RegistrationResult` to a folder.

Files (all poses scan->world; see :mod:`mdgd_pyg.geometry` for the conventions):

=================  ===============================================================================================
``poses.json``     the placed scans' poses, by name
``poses.log``      gt.log-style records ``i j n`` + ``T_ij = P_i^{-1} P_j`` for every pair ``i < j`` of placed scans
                   in the same group (indices are positions in ``report.json``'s ``scans`` list)
``graph.g2o``      the synchronised pose graph (vertices = poses, edges = measured ``T_ij``)
``merged.ply``     the registered scans in one cloud, voxel-downsampled, coloured by scan
``report.json``    per-pair overlap score, ICR, IPR, inliers, chosen/used flags; stage times; unplaced scans
``overview.png``   top and side views of the registered scans, coloured by scan
=================  ===============================================================================================

The two views of ``overview.png`` are along the principal axes of the merged cloud (top: the two axes of largest
spread; side: the first and the smallest), so they show the scene whatever its world frame.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mdgd_pyg.errors import MdgdError
from mdgd_pyg.geometry import relative_pose, se3_apply

__all__ = ["write_report", "scan_colors", "merged_cloud", "OUTPUT_FILES"]

OUTPUT_FILES = ("poses.json", "poses.log", "graph.g2o", "merged.ply", "report.json", "overview.png")


def scan_colors(n: int) -> np.ndarray:
    """``(n, 3)`` distinct RGB colours in ``[0, 1]`` (tab10, then tab20, then hsv)."""
    from matplotlib import colormaps

    if n <= 10:
        return np.asarray(colormaps["tab10"].colors[:n])
    if n <= 20:
        return np.asarray(colormaps["tab20"].colors[:n])
    return colormaps["hsv"](np.linspace(0, 1, n, endpoint=False))[:, :3]


def merged_cloud(result, voxel_size: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Placed scans in world coordinates: ``points (M, 3)``, ``colors (M, 3)``, ``scan index (M,)``.

    Voxel-downsampled at ``voxel_size`` (default: the registration voxel), one point per occupied voxel and scan.
    Only the largest group (component 0) is merged: other groups are in unrelated frames.
    """
    v = float(voxel_size or result.voxel_size)
    cols = scan_colors(result.num_scans)
    pts, col, idx = [], [], []
    for i, (p, placed, comp) in enumerate(zip(result.points, result.placed, result.component, strict=True)):
        if not placed or comp != 0:
            continue
        w = se3_apply(np.asarray(result.poses[i], dtype=np.float64), np.asarray(p, dtype=np.float64))
        _, keep = np.unique(np.floor(w / v).astype(np.int64), axis=0, return_index=True)
        pts.append(w[keep])
        col.append(np.repeat(cols[i][None], len(keep), 0))
        idx.append(np.full(len(keep), i))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(pts), np.concatenate(col), np.concatenate(idx)


def _report_dict(result) -> dict:
    names = result.names
    groups = {}
    for i, c in enumerate(result.component.tolist()):
        if result.placed[i]:
            groups.setdefault(int(c), []).append(names[i])
    return {
        "scans": [
            {"index": i, "name": n, "placed": bool(result.placed[i]), "group": int(result.component[i])}
            for i, n in enumerate(names)
        ],
        "unplaced": result.unplaced(),
        "groups": [groups[c] for c in sorted(groups)],
        "skipped": [{"input": s, "reason": r} for s, r in result.skipped],
        "warnings": list(result.warnings),
        "voxel_size": result.voxel_size,
        "scale": result.scale,
        "times_s": {k: round(float(v), 4) for k, v in result.times.items()},
        "chosen_pairs": [[p.i, p.j] for p in result.pairs if p.chosen],
        "edges": np.asarray(result.edges).T.tolist(),
        "pairs": [p.as_dict(names) for p in result.pairs],
    }


def _overview(path: Path, result, max_points: int = 60000) -> None:
    # The Agg canvas directly: no pyplot, so the caller's backend and figures are left alone.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    pts, col, idx = merged_cloud(result)
    fig = Figure(figsize=(12, 6), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    if len(pts) == 0:
        for ax in axes:
            ax.text(0.5, 0.5, "no scan placed", ha="center", va="center", transform=ax.transAxes)
            ax.set_axis_off()
    else:
        if len(pts) > max_points:  # keep the figure light; the PLY has everything
            sel = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
            pts, col, idx = pts[sel], col[sel], idx[sel]
        c = pts - pts.mean(0)
        _, _, Vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
        q = c @ Vt.T  # principal coordinates, largest spread first
        order = np.random.default_rng(1).permutation(len(q))  # no scan systematically drawn on top
        size = float(np.clip(40000 / len(q), 0.5, 4.0))  # marker area (pt^2): dense enough to read surfaces
        for ax, (a, b), title in ((axes[0], (0, 1), "top (principal axes 1-2)"),
                                  (axes[1], (0, 2), "side (principal axes 1-3)")):
            ax.scatter(q[order, a], q[order, b], c=col[order], s=size, linewidths=0, rasterized=True)
            ax.set_aspect("equal")
            ax.set_title(title)
            ax.set_xticks([])
            ax.set_yticks([])
        cols = scan_colors(result.num_scans)
        handles = [Line2D([], [], marker="o", ls="", color=cols[i], label=result.names[i])
                   for i in sorted(set(idx.tolist()))]
        fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), fontsize=8, frameon=False)
    lost = result.unplaced()
    sub = f"{int(result.placed.sum())}/{result.num_scans} scans placed" + (f"; not placed: {', '.join(lost)}"
                                                                          if lost else "")
    fig.suptitle(sub, fontsize=10)
    fig.tight_layout(rect=(0, 0.06, 1, 0.96))
    fig.savefig(path)


def _g2o_graph(result):
    """Vertices: placed scans; edges: the registered pairs used in the pose graph, ``i j`` carrying ``T_ij`` with
    information ``n_inliers * I`` (the RANSAC evidence; the file is for inspection and re-optimisation)."""
    from mdgd_pyg.io.g2o import PoseGraphFile

    poses = {int(i): np.asarray(result.poses[i], dtype=np.float64) for i in np.flatnonzero(result.placed)}
    edges = [(p.i, p.j, np.asarray(p.T_ij), max(p.n_inliers or 1, 1) * np.eye(6))
             for p in result.pairs if p.chosen and p.flag == ""]
    return PoseGraphFile(poses=poses, edges=edges)


def write_report(result, out_dir: str | Path, figure: bool = True) -> dict[str, Path]:
    """Write the files listed in the module docstring into ``out_dir`` (created); returns ``{file name: path}``.

    Raises:
        MdgdError: ``out_dir`` cannot be created or written.
    """
    from mdgd_pyg.io.g2o import write_g2o
    from mdgd_pyg.io.logs import PairLog, write_gt_log
    from mdgd_pyg.io.poses import write_poses_json
    from mdgd_pyg.io.scans import write_ply

    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise MdgdError(f"{out}: cannot create the output folder ({err.strerror}); choose another --out") from err
    paths = {name: out / name for name in OUTPUT_FILES}
    placed = np.flatnonzero(result.placed)
    poses = np.asarray(result.poses, dtype=np.float64)
    try:
        write_poses_json(paths["poses.json"], [result.names[i] for i in placed], poses[placed])
        records = {
            (int(i), int(j)): relative_pose(poses[i], poses[j])
            for a, i in enumerate(placed) for j in placed[a + 1:]
            if result.component[i] == result.component[j]
        }  # fmt: skip
        write_gt_log(paths["poses.log"], PairLog(matrices=records, num_fragments=result.num_scans))
        write_g2o(paths["graph.g2o"], _g2o_graph(result))
        pts, col, _ = merged_cloud(result)
        write_ply(paths["merged.ply"], pts, col)
        paths["report.json"].write_text(json.dumps(_report_dict(result), indent=1))
        if figure:
            _overview(paths["overview.png"], result)
        else:
            del paths["overview.png"]
    except OSError as err:
        raise MdgdError(f"{out}: cannot write the results ({err}); check the folder's permissions") from err
    return paths
