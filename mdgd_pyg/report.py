r"""Write a :class:`~mdgd_pyg.pipeline.RegistrationResult` to a folder.

Files (all poses scan->world; see :mod:`mdgd_pyg.geometry` for the conventions):

=================  ===============================================================================================
``poses.json``     the placed scans' poses, keyed by ``result.names`` (the scan file names, see
                   :func:`mdgd_pyg.io.scans.scan_display_names`)
``poses.log``      gt.log-style records ``i j n`` + ``T_ij = P_i^{-1} P_j`` for every pair ``i < j`` of placed scans
                   in the same group (indices are positions in ``report.json``'s ``scans`` list)
``graph.g2o``      the synchronised pose graph (vertices = poses, edges = measured ``T_ij``); a comment line
                   ``# <name>`` above each vertex names its scan
``merged.ply``     the registered scans in one cloud, voxel-downsampled, coloured by scan
``report.json``    per-pair overlap score, ICR, IPR, inliers, chosen/used flags; stage times; unplaced scans
``overview.png``   top and side views of the registered scans, coloured by scan
``report.html``    one self-contained page (opens from disk): a 3D view of the merged cloud coloured by scan or by
                   residual with the pose graph over it, per-scan and per-pair tables, stage times
                   (:mod:`mdgd_pyg.report_html`)
=================  ===============================================================================================

The two views of ``overview.png`` are along the principal axes of the merged cloud (top: the two axes of largest
spread; side: the first and the smallest), so they show the scene whatever its world frame. Writing the outputs
imports neither Matplotlib nor PyTorch Geometric (the figure is drawn with NumPy and Pillow, see ``_overview``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mdgd_pyg.errors import MdgdError
from mdgd_pyg.geometry import relative_pose, se3_apply, voxel_keys
from mdgd_pyg.report_colors import scan_colors  # re-exported: mdgd_pyg.report.scan_colors

__all__ = ["write_report", "scan_colors", "merged_cloud", "OUTPUT_FILES"]

OUTPUT_FILES = ("poses.json", "poses.log", "graph.g2o", "merged.ply", "report.json", "overview.png", "report.html")


def merged_cloud(result, voxel_size: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Placed scans in world coordinates: ``points (M, 3)``, ``colors (M, 3)``, ``scan index (M,)``.

    Voxel-downsampled at ``voxel_size`` (default: the registration voxel), one point per occupied voxel and scan
    (the first of the scan's points in it). Only the largest group (component 0) is merged: other groups are in
    unrelated frames.
    """
    v = float(voxel_size or result.voxel_size)
    cols = scan_colors(result.num_scans)
    pts, col, idx = [], [], []
    for i, (p, placed, comp) in enumerate(zip(result.points, result.placed, result.component, strict=True)):
        if not placed or comp != 0:
            continue
        w = se3_apply(np.asarray(result.poses[i], dtype=np.float64), np.asarray(p, dtype=np.float64))
        _, keep = np.unique(voxel_keys(np.floor(w / v).astype(np.int64)), return_index=True)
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
        "names": list(names),  # the keys of poses.json, in scan-index order (also each scan's "name")
        "scans": [
            {"index": i, "name": n, "placed": bool(result.placed[i]), "group": int(result.component[i]),
             "source": result.sources[i] if i < len(result.sources) else None}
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
        "config": result.config.as_dict() if result.config is not None else None,
        "cache_dir": result.cache_dir,
        **({"quality": result.quality} if getattr(result, "quality", None) else {}),
        **({"free_space": result.free_space} if getattr(result, "free_space", None) else {}),
        **({"fine": result.fine.summary()} if getattr(result, "fine", None) is not None else {}),
    }


def _json_value(v):
    """NumPy scalars and arrays (e.g. float32 numbers in ``result.fine.summary()``) as plain JSON values."""
    if isinstance(v, np.generic | np.ndarray):
        return v.tolist()
    raise TypeError(f"{type(v).__name__} is not JSON serialisable")


OVERVIEW_SIZE = (1200, 560)  # pixels of overview.png without its legend rows: two views of 580 x 480 at most
_VIEW_W, _VIEW_H, _TOP, _MARGIN = 580, 480, 56, 13


def _splat(x: np.ndarray, y: np.ndarray, col: np.ndarray, width: int, height: int, radius: int) -> np.ndarray:
    """Points drawn as ``(2 radius + 1)^2``-pixel squares into a white ``uint8`` RGB image, equal scale on both
    axes, ``y`` up, fitted into ``width x height`` pixels (the image is cropped to the points' aspect). A later
    point covers an earlier one (NumPy's fancy assignment writes in order; which point wins a shared pixel is
    only cosmetic)."""
    x0, x1, y0, y1 = float(x.min()), float(x.max()), float(y.min()), float(y.max())
    pad = 0.02 * max(x1 - x0, y1 - y0, 1e-12)
    x0, x1, y0, y1 = x0 - pad, x1 + pad, y0 - pad, y1 + pad
    scale = min((width - 1) / (x1 - x0), (height - 1) / (y1 - y0))
    w_px = min(int(np.ceil((x1 - x0) * scale)) + 1, width)
    h_px = min(int(np.ceil((y1 - y0) * scale)) + 1, height)
    u = np.rint((x - x0) * scale).astype(np.int64)
    v = (h_px - 1) - np.rint((y - y0) * scale).astype(np.int64)  # row 0 at the top
    offsets = np.arange(-radius, radius + 1)
    du, dv = (a.ravel() for a in np.meshgrid(offsets, offsets))
    uu = np.clip(u[:, None] + du[None], 0, w_px - 1).ravel()  # point-major: a point's pixels are contiguous
    vv = np.clip(v[:, None] + dv[None], 0, h_px - 1).ravel()
    img = np.full((h_px * w_px, 3), 255, dtype=np.uint8)
    img[vv * w_px + uu] = np.repeat(np.rint(np.asarray(col) * 255).astype(np.uint8), len(du), axis=0)
    return img.reshape(h_px, w_px, 3)


def _fit(draw, text: str, font, width: int) -> str:
    """``text``, shortened with an ellipsis until it is at most ``width`` pixels wide."""
    if draw.textlength(text, font=font) <= width:
        return text
    while text and draw.textlength(text + "…", font=font) > width:
        text = text[:-1]
    return text + "…"


def _overview(path: Path, result, merged: tuple | None = None, max_points: int = 200000) -> None:
    """Draw ``overview.png``: two views of the merged cloud side by side, titles, a legend of the scans' colours.

    ``merged``: :func:`merged_cloud` of ``result`` when the caller has it already.

    Cost and choices: the figure is drawn with NumPy and Pillow, without Matplotlib, whose import and first
    ``savefig`` alone took 1.3 s of the 1.5 s that writing the kitchen outputs took (then a ``scatter`` of 60 000
    markers, drawn twice because of ``tight_layout``). The points are rasterised in :func:`_splat` (3 x 3 pixel
    squares, 5 x 5 under 20 000 points; a random drawing order so no scan is systematically on top), up to
    ``max_points`` of them (a seeded subsample beyond: the PLY has everything). Text uses Pillow's bundled
    font. Now about 0.1 s on the kitchen.
    """
    from PIL import Image, ImageDraw, ImageFont

    pts, col, idx = merged_cloud(result) if merged is None else merged
    try:  # Pillow's bundled scalable font (Pillow >= 10.1); its fixed bitmap font before that
        font, small, big = (ImageFont.load_default(size=s) for s in (14, 12, 15))
    except TypeError:
        font = small = big = ImageFont.load_default()
    shown = sorted(set(np.asarray(idx).tolist()))
    per_row = 8
    rows = max(1, -(-len(shown) // per_row))
    W, H = OVERVIEW_SIZE[0], OVERVIEW_SIZE[1] + 20 * rows
    canvas = Image.new("RGB", (W, H), "white")
    draw = ImageDraw.Draw(canvas)
    lost = result.unplaced()
    sub = f"{int(result.placed.sum())}/{result.num_scans} scans placed" + (f"; not placed: {', '.join(lost)}"
                                                                          if lost else "")
    draw.text((W / 2, 8), _fit(draw, sub, big, W - 20), fill="black", font=big, anchor="mt")
    boxes = [(_MARGIN + k * (_VIEW_W + 2 * _MARGIN), _TOP) for k in range(2)]
    titles = ("top (principal axes 1-2)", "side (principal axes 1-3)")
    for (bx, by), title in zip(boxes, titles, strict=True):
        draw.text((bx + _VIEW_W / 2, by - 8), title, fill="black", font=font, anchor="mb")
    if len(pts) == 0:
        for bx, by in boxes:
            draw.rectangle((bx, by, bx + _VIEW_W, by + _VIEW_H), outline=(160, 160, 160))
            draw.text((bx + _VIEW_W / 2, by + _VIEW_H / 2), "no scan placed", fill="black", font=font, anchor="mm")
    else:
        if len(pts) > max_points:
            sel = np.random.default_rng(0).choice(len(pts), max_points, replace=False)
            pts, col = pts[sel], col[sel]
        c = pts - pts.mean(0)
        _, _, Vt = np.linalg.svd(c[:: max(1, len(c) // 20000)], full_matrices=False)
        q = c @ Vt.T  # principal coordinates, largest spread first
        order = np.random.default_rng(1).permutation(len(q))
        q, col = q[order], col[order]
        radius = 1 if len(q) > 20000 else 2
        for (bx, by), (a, b) in zip(boxes, ((0, 1), (0, 2)), strict=True):
            img = _splat(q[:, a], q[:, b], col, _VIEW_W - 2, _VIEW_H - 2, radius)
            h, w = img.shape[:2]
            ox, oy = bx + (_VIEW_W - w) // 2, by + (_VIEW_H - h) // 2
            canvas.paste(Image.fromarray(img), (ox, oy))
            draw.rectangle((ox - 1, oy - 1, ox + w, oy + h), outline=(160, 160, 160))
    cols = np.rint(scan_colors(result.num_scans) * 255).astype(int)
    cell = (W - 40) // per_row
    for k, i in enumerate(shown):
        r, cpos = divmod(k, per_row)
        n_in_row = min(per_row, len(shown) - r * per_row)
        x = (W - n_in_row * cell) // 2 + cpos * cell
        y = OVERVIEW_SIZE[1] - 10 + 20 * r
        draw.ellipse((x, y - 5, x + 10, y + 5), fill=tuple(cols[i]))
        draw.text((x + 15, y), _fit(draw, str(result.names[i]), small, cell - 22), fill="black", font=small,
                  anchor="lm")
    canvas.save(path, format="PNG")


def _g2o_graph(result):
    """Vertices: placed scans; edges: the registered pairs used in the pose graph, ``i j`` carrying ``T_ij`` with
    information ``n_inliers * I`` (the RANSAC evidence; the file is for inspection and re-optimisation)."""
    from mdgd_pyg.io.g2o import PoseGraphFile

    poses = {int(i): np.asarray(result.poses[i], dtype=np.float64) for i in np.flatnonzero(result.placed)}
    edges = [(p.i, p.j, np.asarray(p.T_ij), max(p.n_inliers or 1, 1) * np.eye(6))
             for p in result.pairs if p.chosen and p.flag == ""]
    return PoseGraphFile(poses=poses, edges=edges)


def _name_g2o_vertices(path: Path, result) -> None:
    """Put a comment line ``# <name>`` before each ``VERTEX_SE3:QUAT <i>`` line of a written g2o file.

    :func:`mdgd_pyg.io.g2o.write_g2o` writes no comments, so they are added here; g2o readers (ours and g2o's own)
    skip lines starting with ``#``. Line breaks in a name become spaces (a name cannot end the comment early).
    """
    lines = path.read_text().splitlines(keepends=True)
    out = ["# mdgd graph.g2o: vertex i = scan i of report.json (name in the comment above it), poses scan -> "
           "world; edge i j = measured T_ij\n"]
    for ln in lines:
        tok = ln.split(maxsplit=2)
        if len(tok) >= 2 and tok[0] == "VERTEX_SE3:QUAT":
            name = " ".join(str(result.names[int(tok[1])]).splitlines())
            out.append(f"# {name}\n")
        out.append(ln)
    path.write_text("".join(out))


def write_report(result, out_dir: str | Path, figure: bool = True, html: bool = True) -> dict[str, Path]:
    """Write the files listed in the module docstring into ``out_dir`` (created); returns ``{file name: path}``.
    ``figure=False`` leaves out ``overview.png``, ``html=False`` ``report.html``.

    The files are written into a hidden folder inside ``out_dir`` first and moved into place (``os.replace``) only
    when all of them are written, so an interrupted run leaves the previous results whole (``--resume`` reads
    them), never a mix of old and half-written files.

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
    import os
    import shutil

    tmp = out / f".writing-{os.getpid()}"
    paths = {name: tmp / name for name in OUTPUT_FILES}
    placed = np.flatnonzero(result.placed)
    poses = np.asarray(result.poses, dtype=np.float64)
    try:
        tmp.mkdir(exist_ok=True)
        write_poses_json(paths["poses.json"], [result.names[i] for i in placed], poses[placed])
        records = {
            (int(i), int(j)): relative_pose(poses[i], poses[j])
            for a, i in enumerate(placed) for j in placed[a + 1:]
            if result.component[i] == result.component[j]
        }  # fmt: skip
        write_gt_log(paths["poses.log"], PairLog(matrices=records, num_fragments=result.num_scans))
        write_g2o(paths["graph.g2o"], _g2o_graph(result))
        _name_g2o_vertices(paths["graph.g2o"], result)
        merged = merged_cloud(result)  # once, for the PLY and the figure
        write_ply(paths["merged.ply"], merged[0], merged[1])
        paths["report.json"].write_text(json.dumps(_report_dict(result), indent=1, default=_json_value))
        if figure:
            _overview(paths["overview.png"], result, merged)
        else:
            del paths["overview.png"]
        if html:
            from mdgd_pyg.report_html import write_html

            write_html(paths["report.html"], result)
        else:
            del paths["report.html"]
        for name, path in paths.items():
            os.replace(path, out / name)
        tmp.rmdir()
    except OSError as err:
        raise MdgdError(f"{out}: cannot write the results ({err}); check the folder's permissions") from err
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return {name: out / name for name in paths}
