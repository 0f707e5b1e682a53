r"""``report.html``: one self-contained page (opens from disk, no server) to look at a registration result.

What is on it:

* an interactive 3D view (plotly) of the merged cloud of the largest group, one trace per scan (the legend toggles
  scans), coloured by scan (:func:`mdgd_pyg.report_colors.scan_colors`) or, with the button above the view, by residual
  (each point's point-to-plane distance to the nearest other scan; grey: no other scan near);
* the pose graph over it: a line between the world centroids of the two scans of each edge of ``result.edges``,
  coloured by the pair's ICR (hover an edge's midpoint for its numbers);
* tables (click a header to sort): per scan (placed, group, points, fine-stage status and how far it moved the
  scan, residual median) and per pair (overlap score, matches, ICR, IPR, inliers, residual, chosen, used or why
  not, and the fine stage's overlap / before / after for the pair when it has one); stage times, warnings and
  ``result.quality``.

Residuals: the fine stage's own (``result.fine.points`` / ``residual``: a sample of each scan at its finest scale)
when it kept them, else computed here with :func:`mdgd_pyg.metrics.crispness` on ``result.points`` within the
registration voxel (normals estimated where needed), measuring only the drawn points (``max_queries``) while every
point serves as a neighbour. Size: at most ``max_points`` points are drawn (:data:`HTML_MAX_POINTS`, shared evenly
between scans, a seeded random subset of each), coordinates and residuals as float32 typed arrays (base64 in the
page), plus plotly.js itself (about 4.8 MB) inline.
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

import numpy as np

from mdgd_pyg.report_colors import scan_colors

__all__ = ["write_html", "HTML_MAX_POINTS", "shown_points"]

HTML_MAX_POINTS = 200_000
_GREY = "#c8c8c8"  # residual colour of points with no other scan within the radius
_VIRIDIS = ("#440154", "#482878", "#3e4989", "#31688e", "#26828e", "#1f9e89", "#35b779", "#6ece58", "#b5de2b",
            "#fde725")
_EDGE_SCALE = [[0.0, "#d62728"], [0.5, "#ffbf00"], [1.0, "#2ca02c"]]  # low confidence red, high green


def _typed(a, dtype: str = "f4") -> dict:
    """A plotly.js typed-array spec (``{"dtype", "bdata"}``, base64 of the raw little-endian values)."""
    arr = np.ascontiguousarray(np.asarray(a), dtype=np.dtype(dtype).newbyteorder("<"))
    return {"dtype": dtype, "bdata": base64.b64encode(arr.tobytes()).decode("ascii")}


def _share(sizes: list[int], budget: int) -> list[int]:
    """Per-scan point counts: ``min(size, an even share of the budget)``, the shares small scans leave over given
    to the others (water-filling)."""
    caps = [0] * len(sizes)
    order = sorted((s, i) for i, s in enumerate(sizes) if s > 0)
    left, todo = int(budget), len(order)
    for s, i in order:
        caps[i] = min(s, left // todo)
        left -= caps[i]
        todo -= 1
    return caps


def _fine_clouds(result):
    """``(points, residual)`` of the fine stage when it kept them for every scan, else ``None``."""
    fine = result.fine
    n = result.num_scans
    pts, res = (list(getattr(fine, k, None) or []) for k in ("points", "residual")) if fine is not None else ([], [])
    if len(pts) == n and len(res) == n and all(len(p) == len(r) for p, r in zip(pts, res, strict=True)):
        return pts, res
    return None


def shown_points(result, max_points: int = HTML_MAX_POINTS) -> dict:
    """The points the page draws and their residuals.

    Returns a dict: ``scans`` (indices drawn: placed, component 0), ``world`` and ``residual`` (one ``(k_i, 3)``
    float64 / ``(k_i,)`` array per drawn scan, ``nan`` residual: no other scan near), ``total`` (points of the
    drawn scans before the cap), ``source`` (a sentence saying where the residuals come from) and ``radius``.
    """
    n = result.num_scans
    use = np.asarray(result.placed, dtype=bool) & (np.asarray(result.component) == 0)
    fine = _fine_clouds(result)
    src = fine[0] if fine is not None else result.points
    sizes = [len(src[i]) if use[i] else 0 for i in range(n)]
    poses = np.asarray(result.poses, dtype=np.float64)
    radius = float(result.voxel_size)
    if fine is None and int(np.count_nonzero(np.asarray(sizes) > 0)) >= 2:
        from mdgd_pyg.metrics import crispness

        # Every point of a scan is a neighbour; only the drawn ones (a seeded sample) are measured.
        share = max(1, max_points // int(np.count_nonzero(np.asarray(sizes) > 0)))
        c = crispness([np.asarray(p, dtype=np.float64) for p in result.points], None, poses, max_distance=radius,
                      use=use & (np.asarray(sizes) > 0), max_queries=share, seed=0)
        sel = {i: np.asarray(c.queried[i]) for i in range(n) if sizes[i] > 0}
        residual = {i: c.per_point[i][sel[i]] for i in sel}
        source = (f"distance of the nearest other scan's point within {radius:.4g} (the registration "
                  f"voxel) from the point's tangent plane, computed for this page with metrics.crispness")
    else:
        caps = _share(sizes, max_points)
        rng = np.random.default_rng(0)
        sel = {i: np.arange(sizes[i]) if caps[i] >= sizes[i] else np.sort(rng.choice(sizes[i], caps[i], replace=False))
               for i in range(n) if caps[i] > 0}
        if fine is not None:
            residual = {i: np.asarray(fine[1][i], dtype=np.float64)[sel[i]] for i in sel}
            source = "the fine stage's residuals (a sample of each scan at its finest scale)"
        else:
            residual = {i: np.full(len(sel[i]), np.nan) for i in sel}
            source = "no residuals: fewer than two scans placed together"
    scans = sorted(sel)
    world = {i: np.asarray(src[i], dtype=np.float64)[sel[i]] @ poses[i, :3, :3].T + poses[i, :3, 3] for i in scans}
    return {"scans": scans, "world": [world[i] for i in scans], "residual": [residual[i] for i in scans],
            "total": sum(sizes), "source": source, "radius": radius}


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(round(float(c) * 255)):02x}" for c in rgb)


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return ""
    if isinstance(v, bool | np.bool_):
        return "yes" if v else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return "" if not math.isfinite(float(v)) else f"{float(v):.{digits}g}"
    return str(v)


def _edges(result) -> list[tuple[int, int]]:
    """Unordered pairs ``i < j`` of ``result.edges`` between drawn scans (placed, component 0)."""
    e = np.asarray(result.edges).reshape(2, -1)
    ok = np.asarray(result.placed, dtype=bool) & (np.asarray(result.component) == 0)
    return sorted({(min(int(s), int(t)), max(int(s), int(t))) for s, t in e.T if ok[s] and ok[t] and s != t})


def _figure(result, shown: dict) -> dict:
    """The plotly figure as a plain dict (arrays already typed-array specs)."""
    cols = scan_colors(result.num_scans)
    names = result.names
    scans, unit = shown["scans"], "scan units"
    finite = np.concatenate([r[np.isfinite(r)] for r in shown["residual"]]) if scans else np.zeros(0)
    cmax = float(np.percentile(finite, 95)) if finite.size else 1.0
    cmax = cmax if cmax > 0 else 1.0
    cmin = -0.05 * cmax  # the grey band below 0 holds the points without a neighbour
    g = (0 - cmin) / (cmax - cmin)
    scale = [[0.0, _GREY], [g, _GREY]] + [[g + (1 - g) * k / (len(_VIRIDIS) - 1), c] for k, c in enumerate(_VIRIDIS)]
    size = 2.0 if sum(len(w) for w in shown["world"]) < 60000 else 1.4
    colorbar = {"title": {"text": f"residual ({unit})", "side": "top"}, "orientation": "h", "x": 0.27, "y": -0.02,
                "len": 0.45, "thickness": 12, "tickvals": [float(v) for v in np.linspace(0, cmax, 5)],
                "tickformat": ".2g"}
    data, res_specs = [], []
    for k, (i, w, r) in enumerate(zip(scans, shown["world"], shown["residual"], strict=True)):
        res_specs.append(_typed(np.where(np.isfinite(r), np.minimum(r, cmax), cmin)))
        data.append({
            "type": "scatter3d", "mode": "markers", "name": str(names[i]), "legendgroup": f"scan{i}",
            "x": _typed(w[:, 0]), "y": _typed(w[:, 1]), "z": _typed(w[:, 2]),
            "marker": {"size": size, "color": _hex(cols[i]), "colorscale": scale, "cmin": cmin, "cmax": cmax,
                       "showscale": False, **({"colorbar": colorbar} if k == 0 else {})},
            "hoverinfo": "name", "uid": f"scan{i}",
        })  # fmt: skip
    # The pose graph: centroids, edges coloured by ICR.
    cent = {i: w.mean(0) for i, w in zip(scans, shown["world"], strict=True)}
    edges = [(i, j) for i, j in _edges(result) if i in cent and j in cent]
    if edges:
        recs = {}
        for p in result.pairs:
            recs[(p.i, p.j)] = p
        conf = np.array([_nan(recs[e].icr) if e in recs else np.nan for e in edges])
        good = conf[np.isfinite(conf)]
        lo, hi = (float(good.min()), float(good.max())) if good.size else (0.0, 1.0)
        hi = hi if hi > lo else lo + 1e-6
        conf = np.where(np.isfinite(conf), conf, lo)
        xs, ys, zs, cs = [], [], [], []
        for (i, j), c in zip(edges, conf, strict=True):
            for axis, out in zip(range(3), (xs, ys, zs), strict=True):
                out.extend([float(cent[i][axis]), float(cent[j][axis]), None])
            cs.extend([float(c), float(c), float(c)])
        data.append({"type": "scatter3d", "mode": "lines", "name": "pose graph", "legendgroup": "graph",
                     "showlegend": False,  # a legend icon of a line with a colour array logs a colour warning
                     "x": xs, "y": ys, "z": zs, "hoverinfo": "skip",
                     "line": {"width": 5, "color": cs, "colorscale": _EDGE_SCALE, "cmin": lo, "cmax": hi}})
        mid = np.array([(cent[i] + cent[j]) / 2 for i, j in edges])
        text = []
        for (i, j), c in zip(edges, conf, strict=True):
            p = recs.get((i, j))
            text.append(f"{html.escape(str(names[i]))} – {html.escape(str(names[j]))}<br>ICR {_fmt(c)}" + (
                f", IPR {_fmt(p.ipr)}, inliers {_fmt(p.n_inliers)}<br>overlap {_fmt(p.overlap)}, "
                f"matches {p.n_matches}" if p is not None else ""))
        data.append({"type": "scatter3d", "mode": "markers", "name": "edge", "legendgroup": "graph",
                     "showlegend": False, "x": mid[:, 0].tolist(), "y": mid[:, 1].tolist(), "z": mid[:, 2].tolist(),
                     "hovertext": text, "hoverinfo": "text",
                     "marker": {"size": 3, "color": conf.tolist(), "colorscale": _EDGE_SCALE, "cmin": lo, "cmax": hi,
                                "showscale": True,
                                "colorbar": {"title": {"text": "pose-graph edge ICR", "side": "top"},
                                             "orientation": "h", "x": 0.77, "y": -0.02, "len": 0.4,
                                             "thickness": 12}}})
    if cent:
        c = np.array([cent[i] for i in scans])
        data.append({"type": "scatter3d", "mode": "markers", "name": "pose graph", "legendgroup": "graph",
                     "x": c[:, 0].tolist(), "y": c[:, 1].tolist(), "z": c[:, 2].tolist(),
                     "hovertext": [html.escape(str(names[i])) for i in scans], "hoverinfo": "text",
                     "marker": {"size": 5, "color": [_hex(cols[i]) for i in scans],
                                "line": {"color": "#000000", "width": 1}}})
    s = list(range(len(scans)))
    by_scan = {"marker.color": [_hex(cols[i]) for i in scans], "marker.showscale": [False] * len(s)}
    by_residual = {"marker.color": res_specs, "marker.showscale": [k == 0 for k in s]}
    layout = {
        "height": 720, "margin": {"l": 0, "r": 0, "t": 40, "b": 70},
        "scene": {"aspectmode": "data", "xaxis": {"title": {"text": "x"}}, "yaxis": {"title": {"text": "y"}},
                  "zaxis": {"title": {"text": "z"}}},
        "legend": {"itemsizing": "constant", "title": {"text": "scans (click to hide)"}},
        "uirevision": "keep",
        "updatemenus": [{
            "type": "buttons", "direction": "right", "x": 0.0, "y": 1.06, "xanchor": "left", "yanchor": "top",
            "showactive": True, "active": 0, "pad": {"r": 4, "t": 0},
            "buttons": [{"label": "colour by scan", "method": "restyle", "args": [by_scan, s]},
                        {"label": "colour by residual", "method": "restyle", "args": [by_residual, s]}],
        }] if scans else [],
    }  # fmt: skip
    if not scans:
        layout["annotations"] = [{"text": "no scan placed", "showarrow": False, "x": 0.5, "y": 0.5,
                                  "xref": "paper", "yref": "paper", "font": {"size": 20}}]
    return {"data": data, "layout": layout}


def _nan(v) -> float:
    return float("nan") if v is None else float(v)


def _table(tid: str, header: list[str], rows: list[list], caption: str = "") -> str:
    """A plain HTML table; every cell's text escaped; numbers carry ``data-v`` for sorting."""
    out = [f'<table id="{tid}" class="sortable">']
    if caption:
        out.append(f"<caption>{html.escape(caption)}</caption>")
    out.append("<thead><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr></thead><tbody>")
    for row in rows:
        cells = []
        for v in row:
            num = isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)
            if num and math.isfinite(float(v)):
                cells.append(f'<td class="n" data-v="{float(v)!r}">{html.escape(_fmt(v))}</td>')
            else:
                cells.append(f"<td>{html.escape(_fmt(v))}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _scan_rows(result, shown: dict) -> tuple[list[str], list[list]]:
    fine = result.fine
    med = {i: (float(np.nanmedian(r)) if np.isfinite(r).any() else None)
           for i, r in zip(shown["scans"], shown["residual"], strict=True)}
    drawn = {i: len(w) for i, w in zip(shown["scans"], shown["world"], strict=True)}
    header = ["#", "scan", "placed", "group", "points", "drawn", "fine status", "moved (deg)", "moved (units)",
              "residual median"]
    rows = []
    for i, name in enumerate(result.names):
        st = md = mv = None
        if fine is not None:
            st = fine.status[i] if i < len(fine.status) else None
            md = float(np.asarray(fine.moved_deg)[i]) if i < len(fine.moved_deg) else None
            mv = float(np.asarray(fine.moved)[i]) if i < len(fine.moved) else None
        rows.append([i, name, bool(result.placed[i]), int(result.component[i]), len(result.points[i]),
                     drawn.get(i, 0), st, md, mv, med.get(i)])
    return header, rows


def _pair_rows(result) -> tuple[list[str], list[list]]:
    fine = {(p.i, p.j): p for p in (result.fine.pairs if result.fine is not None else [])}
    names = result.names
    header = ["scan i", "scan j", "overlap score", "matches", "ICR", "IPR", "inliers", "residual", "chosen",
              "used", "flag", "bridge"]
    if fine:
        header += ["fine overlap", "fine before", "fine after"]
    rows = []
    for p in result.pairs:
        row = [names[p.i], names[p.j], float(p.overlap), int(p.n_matches), p.icr, p.ipr, p.n_inliers, p.residual,
               bool(p.chosen), p.chosen and p.flag == "", p.flag, bool(p.bridge)]
        if fine:
            f = fine.get((p.i, p.j))
            row += [f.overlap, f.before, f.after] if f is not None else [None, None, None]
        rows.append(row)
    return header, rows


def _quality_html(result, shown: dict) -> str:
    parts = []
    res = np.concatenate(shown["residual"]) if shown["scans"] else np.zeros(0)
    ok = res[np.isfinite(res)]
    if ok.size:
        parts.append(f"<li>residual of the drawn points (the colours of the 3D view): median {_fmt(np.median(ok))}, "
                     f"p90 {_fmt(np.percentile(ok, 90))} ({_fmt(100 * ok.size / res.size, 2)} % of them have another "
                     f"scan within {_fmt(shown['radius'])})</li>")
    for key, label in (("crispness", "crispness (final poses)"), ("crispness_gt", "crispness (ground truth)")):
        q = (result.quality or {}).get(key)
        if q:
            parts.append(f"<li>{html.escape(label)}: median {html.escape(_fmt(q.get('median')))}, p90 "
                         f"{html.escape(_fmt(q.get('p90')))} (coverage {html.escape(_fmt(q.get('coverage')))}, "
                         f"radius {html.escape(_fmt(q.get('max_distance')))})</li>")
    fine = result.fine
    if fine is not None:
        for key, q in (("before", fine.crispness_before), ("after", fine.crispness_after)):
            if q:
                parts.append(f"<li>crispness {key} the fine stage: median {html.escape(_fmt(q.get('median')))}, p90 "
                             f"{html.escape(_fmt(q.get('p90')))}</li>")
        parts.append(f"<li>fine stage: {html.escape(str(fine.mode))}, scales "
                     f"{html.escape(', '.join(_fmt(s) for s in fine.scales))}, {fine.iterations} steps accepted, "
                     f"{fine.rejected} rejected</li>")
        parts.extend(f"<li>{html.escape(str(n))}</li>" for n in fine.notes)
    return "<ul>" + "".join(parts) + "</ul>" if parts else "<p>no residuals (fewer than two scans placed together)</p>"


_SORT_JS = """
document.querySelectorAll("table.sortable").forEach(function (t) {
  t.querySelectorAll("th").forEach(function (th, col) {
    th.addEventListener("click", function () {
      var body = t.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var asc = th.getAttribute("data-dir") !== "asc";
      t.querySelectorAll("th").forEach(function (h) { h.removeAttribute("data-dir"); });
      th.setAttribute("data-dir", asc ? "asc" : "desc");
      rows.sort(function (a, b) {
        var x = a.cells[col], y = b.cells[col], vx = x.getAttribute("data-v"), vy = y.getAttribute("data-v");
        var r = (vx !== null && vy !== null) ? parseFloat(vx) - parseFloat(vy)
          : (vx !== null ? -1 : (vy !== null ? 1 : x.textContent.localeCompare(y.textContent)));
        return asc ? r : -r;
      });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""

_CSS = """
body { font-family: system-ui, sans-serif; margin: 1em 2em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 2px 6px; }
th { background: #f0f0f0; cursor: pointer; position: sticky; top: 0; }
th[data-dir="asc"]::after { content: " \\25B2"; } th[data-dir="desc"]::after { content: " \\25BC"; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
caption { text-align: left; color: #555; padding: 2px 0; }
.note { color: #555; font-size: 13px; }
.scroll { max-height: 32em; overflow: auto; display: inline-block; }
"""


def render_html(result, max_points: int = HTML_MAX_POINTS) -> str:
    """The page as a string (see the module docstring)."""
    import plotly.io as pio

    shown = shown_points(result, max_points)
    fig = _figure(result, shown)
    plot = pio.to_html(fig, include_plotlyjs=True, full_html=False, validate=False, div_id="cloud",
                       config={"displaylogo": False, "responsive": True})
    placed = int(np.asarray(result.placed).sum())
    drawn = sum(len(w) for w in shown["world"])
    title = f"mdgd registration: {placed}/{result.num_scans} scans placed"
    lost = result.unplaced()
    groups = sorted(set(np.asarray(result.component)[np.asarray(result.placed, dtype=bool)].tolist()))
    sh, srows = _scan_rows(result, shown)
    ph, prows = _pair_rows(result)
    times = [[k, round(float(v), 3)] for k, v in result.times.items()]
    warn = "".join(f"<li>{html.escape(str(w))}</li>" for w in result.warnings) or "<li>none</li>"
    note = (f"{drawn} of the {shown['total']} points of the {len(shown['scans'])} scans of the largest group drawn "
            f"(a seeded random subset of each scan; merged.ply has the whole cloud). Residual: {shown['source']}; "
            f"grey: no other scan within {shown['radius']:.4g}. Pose-graph edges join the scans' centroids, coloured "
            f"by the pair's ICR; hover an edge's midpoint for its numbers.")
    if len(groups) > 1:
        note += f" {len(groups) - 1} other group(s) are in their own frames and not drawn (see the scans table)."
    return "\n".join([
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{html.escape(title)}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f'<p class="note">voxel size {_fmt(result.voxel_size)}, scale {_fmt(result.scale)}, total '
        f"{_fmt(result.times.get('total'))} s" + (f"; not placed: {html.escape(', '.join(lost))}" if lost else "")
        + "</p>",
        plot, f'<p class="note">{html.escape(note)}</p>',
        "<h2>Quality</h2>", _quality_html(result, shown),
        "<h2>Scans</h2>", '<div class="scroll">', _table("scans", sh, srows), "</div>",
        "<h2>Pairs</h2>", '<div class="scroll">',
        _table("pairs", ph, prows, "used: in the pose graph; flag: why not"), "</div>",
        "<h2>Stage times</h2>", _table("times", ["stage", "seconds"], times),
        "<h2>Warnings</h2>", f"<ul>{warn}</ul>",
        f'<script id="report-meta" type="application/json">{_meta(result, shown)}</script>',
        f"<script>{_SORT_JS}</script>", "</body></html>",
    ])  # fmt: skip


def _meta(result, shown: dict) -> str:
    """A few numbers for scripts and tests, as JSON safe inside a ``<script>`` element."""
    d = {"num_scans": result.num_scans, "drawn_scans": [result.names[i] for i in shown["scans"]],
         "drawn_points": int(sum(len(w) for w in shown["world"])), "residual_source": shown["source"]}
    return json.dumps(d).replace("</", "<\\/")


def write_html(path: str | Path, result, max_points: int = HTML_MAX_POINTS) -> None:
    """Write ``report.html`` for ``result`` to ``path``."""
    Path(path).write_text(render_html(result, max_points), encoding="utf-8")
