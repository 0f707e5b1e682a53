"""``report.html`` (:mod:`mdgd_pyg.report_html`): its content, its size for 100 scans, and the page in a real
headless browser (Debian's ``chromium`` driven by playwright): it loads from ``file://`` without console errors,
the 3D view draws the points, the residual button recolours them, and the scans table has a row per scan.

Chromium comes from the system (``make setup`` installs it with apt-get, as it does libusb); playwright's own
browser download is not used. Without chromium the browser test tries ``apt-get install chromium`` once and skips,
saying why, only when that fails too."""

from __future__ import annotations

import dataclasses
import io
import json
import os
import re
import shutil
import subprocess
import time

import numpy as np
import pytest

from mdgd_pyg.pipeline import RegistrationResult, register_scans
from mdgd_pyg.report import OUTPUT_FILES, scan_colors, write_report
from mdgd_pyg.report_html import render_html, shown_points, write_html
from mdgd_pyg.synth import demo_scene

BROWSER_POINTS = 8000  # the machinery of the full page; software WebGL (swiftshader) restyles fewer points faster


@pytest.fixture(scope="module")
def demo_result() -> RegistrationResult:
    """The demo scene's 8 scans: two groups (6 + 2), so the page has a scan that is placed but not drawn."""
    s = demo_scene(0)
    return register_scans(list(s.scans), voxel_size=s.voxel_size, max_keypoints=1500, progress=False)


def replicated(result: RegistrationResult, n: int) -> RegistrationResult:
    """A synthetic ``n``-scan result: copies of ``result``'s largest group side by side (each copy shifted by 80 %
    of the group's extent, so neighbouring copies overlap), all in one group, edges copied with the scans."""
    base = [i for i in range(result.num_scans) if result.placed[i] and result.component[i] == 0]
    world = [result.points[i] @ result.poses[i, :3, :3].T + result.poses[i, :3, 3] for i in base]
    ext = np.ptp(np.concatenate(world), axis=0)
    names, poses, points, edges, pairs = [], [], [], [], []
    e = np.asarray(result.edges)
    for k in range(-(-n // len(base))):
        for i in base:
            if len(names) == n:
                break
            P = result.poses[i].copy()
            P[0, 3] += 0.8 * ext[0] * k
            names.append(f"copy{k}/{result.names[i]}")
            poses.append(P)
            points.append(result.points[i])
        off = k * len(base)
        for s, t in e.T:
            if s in base and t in base and off + base.index(t) < n and off + base.index(s) < n:
                edges.append((off + base.index(s), off + base.index(t)))
        for p in result.pairs:
            if p.i in base and p.j in base and off + base.index(p.j) < n:
                pairs.append(dataclasses.replace(p, i=off + base.index(p.i), j=off + base.index(p.j)))
    return dataclasses.replace(
        result, names=names, poses=np.stack(poses), placed=np.ones(n, dtype=bool), component=np.zeros(n, dtype=int),
        points=points, edges=np.array(edges).T, pairs=pairs, sources=[None] * n, fine=None, quality={})


def test_write_report_writes_the_page_unless_told_not_to(demo_result, tmp_path):
    files = write_report(demo_result, tmp_path / "a", figure=False)
    assert "report.html" in OUTPUT_FILES and files["report.html"].stat().st_size > 1e6
    files = write_report(demo_result, tmp_path / "b", figure=False, html=False)
    assert "report.html" not in files and not (tmp_path / "b" / "report.html").exists()


def test_cli_no_html_flag():
    from mdgd_pyg.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["register", "a.ply", "--out", "o"]).no_html is False
    assert parse(["register", "a.ply", "--out", "o", "--no-html"]).no_html is True
    assert parse(["demo", "--no-html"]).no_html is True


def test_page_is_self_contained_and_lists_every_scan_and_pair(demo_result, tmp_path):
    r = demo_result
    page = render_html(r)
    tags = re.findall(r"<script\b[^>]*>", page)
    assert len(tags) >= 3 and not [t for t in tags if "src=" in t]  # plotly.js inline: the page opens offline
    scans_table = page.split('<table id="scans"', 1)[1].split("</table>", 1)[0]
    assert scans_table.count("<tr>") == r.num_scans + 1  # + the header
    for name in r.names:
        assert f"<td>{name}</td>" in scans_table
    pairs_table = page.split('<table id="pairs"', 1)[1].split("</table>", 1)[0]
    assert pairs_table.count("<tr>") == len(r.pairs) + 1
    for stage in r.times:
        assert f"<td>{stage}</td>" in page
    meta = json.loads(re.search(r'<script id="report-meta" type="application/json">(.*?)</script>', page).group(1))
    drawn = [r.names[i] for i in range(r.num_scans) if r.placed[i] and r.component[i] == 0]
    assert meta["num_scans"] == r.num_scans and meta["drawn_scans"] == drawn


def test_residuals_are_computed_when_the_fine_stage_kept_none(demo_result):
    r = dataclasses.replace(demo_result, fine=None)
    shown = shown_points(r)
    assert shown["radius"] == r.voxel_size and "crispness" in shown["source"]
    drawn = [i for i in range(r.num_scans) if r.placed[i] and r.component[i] == 0]
    assert [len(w) for w in shown["world"]] == [len(r.points[i]) for i in drawn]  # all fit under the cap
    res = np.concatenate(shown["residual"])
    assert np.isfinite(res).mean() > 0.2 and np.nanmedian(res) < r.voxel_size / 2
    capped = shown_points(r, max_points=6000)
    assert [len(w) for w in capped["world"]] == [1000] * len(drawn) and capped["radius"] == r.voxel_size
    assert abs(np.nanmedian(np.concatenate(capped["residual"])) - np.nanmedian(res)) < 0.2 * np.nanmedian(res)


def test_the_fine_stages_residuals_and_numbers_are_used(demo_result, tmp_path):
    from mdgd_pyg.fine import FinePair, FineResult

    r = demo_result
    n = r.num_scans
    rng = np.random.default_rng(0)
    pts = [np.asarray(p[::2], dtype=np.float32) for p in r.points]
    fine = FineResult(mode="joint", poses=r.poses, moved_deg=np.full(n, 0.25), moved=np.full(n, 0.004),
                      status=["refined"] * n,
                      pairs=[FinePair(0, 1, np.float32(0.61), 900, 0.0123, 0.0045, True)],  # float32 into the JSON
                      scales=(0.05, 0.025), points=pts,
                      residual=[rng.uniform(0, 0.01, len(p)).astype(np.float32) for p in pts])
    rf = dataclasses.replace(r, fine=fine, quality={"crispness": {"median": 0.0042, "p90": 0.011}})
    page = render_html(rf)
    assert "the fine stage&#x27;s residuals" in page and "refined" in page and "0.0045" in page
    assert "0.0042" in page and "0.011" in page
    rep = json.loads(write_report(rf, tmp_path, figure=False, html=False)["report.json"].read_text())
    assert rep["fine"]["pairs"][0]["after"] == 0.0045 and rep["quality"]["crispness"]["median"] == 0.0042


def test_page_for_100_scans_is_under_20_mb(demo_result, tmp_path):
    big = replicated(demo_result, 100)
    t = time.perf_counter()
    write_html(tmp_path / "report.html", big)
    seconds = time.perf_counter() - t
    size = (tmp_path / "report.html").stat().st_size
    print(f"report.html for 100 scans: {size / 1e6:.1f} MB in {seconds:.1f} s")
    assert size < 20e6
    page = (tmp_path / "report.html").read_text()
    assert page.split('<table id="scans"', 1)[1].split("</table>", 1)[0].count("<tr>") == 101


# --- the page in a browser ---------------------------------------------------------------------------------------


def _chromium() -> str:
    """Debian's chromium; installed with apt-get when it is missing and this user may (root or sudo)."""
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path:
        return path
    apt = shutil.which("apt-get")
    sudo = [] if os.geteuid() == 0 else (["sudo", "-n"] if shutil.which("sudo") else None)
    why = "no apt-get" if apt is None else "not root and no sudo" if sudo is None else ""
    if not why:
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        proc = subprocess.run([*sudo, "sh", "-c", "apt-get update -qq && apt-get install -y -qq chromium"],
                              capture_output=True, text=True, env=env, timeout=900)
        path = shutil.which("chromium")
        why = f"apt-get install chromium failed: {proc.stderr.strip()[-300:]}"
    if not path:
        pytest.skip(f"chromium is not installed and could not be installed ({why}); run `make setup`")
    return path


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is a dev dependency: make setup")
    exe = _chromium()
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=["--enable-unsafe-swiftshader", "--disable-gpu"])
        yield b
        b.close()


def _scan_coloured_pixels(png: bytes, colors: np.ndarray) -> np.ndarray:
    """How many pixels of the screenshot are within a few levels of each of ``colors`` ``(n, 3)`` in [0, 1]."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16).reshape(-1, 3)
    ref = np.rint(np.asarray(colors) * 255).astype(np.int16)
    return np.array([(np.abs(img - c).max(1) <= 6).sum() for c in ref])


def test_page_in_headless_chromium(browser, demo_result, tmp_path):
    r = demo_result
    path = tmp_path / "report.html"
    write_html(path, r, max_points=BROWSER_POINTS)
    page = browser.new_page(viewport={"width": 1100, "height": 800}, device_scale_factor=1)
    problems = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(path.as_uri(), timeout=60000)
    page.wait_for_function("() => { const gd = document.getElementById('cloud'); return gd && gd._fullLayout && "
                           "gd.querySelector('.gl-container canvas'); }", timeout=60000)
    page.wait_for_timeout(300)
    assert page.evaluate("() => !!document.querySelector('#cloud canvas').getContext('webgl')"), "no WebGL"
    drawn = [i for i in range(r.num_scans) if r.placed[i] and r.component[i] == 0]
    cols = scan_colors(r.num_scans)[drawn]
    before = _scan_coloured_pixels(page.locator("#cloud").screenshot(), cols)
    # Drawn points, not only the legend's swatches (about 100 pixels each): several scans' colours, many pixels.
    assert (before > 400).sum() >= 3 and before.sum() > 5000, before
    rows = page.locator("#scans tbody tr")
    assert rows.count() == r.num_scans
    assert [rows.nth(k).locator("td").nth(1).inner_text() for k in range(r.num_scans)] == list(r.names)
    page.get_by_text("colour by residual").click()
    page.wait_for_function("() => document.getElementById('cloud').data[0].marker.showscale === true")
    page.wait_for_timeout(300)
    after = _scan_coloured_pixels(page.locator("#cloud").screenshot(), cols)
    print("scan-coloured pixels before / after the residual button:", before, after)
    assert after.sum() < before.sum() / 4, (before, after)  # recoloured by residual
    page.locator("#scans th").nth(9).click()  # sorting by a column keeps every row
    assert rows.count() == r.num_scans
    page.close()
    assert not problems, "\n".join(problems)
