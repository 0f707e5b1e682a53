"""``mdgd register`` and ``mdgd demo`` from the command line (in-process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_bad_input import run_cli
from test_pipeline import box_scans

from mdgd_pyg.report import OUTPUT_FILES

ROOT = Path(__file__).resolve().parents[1]


def test_register_help_documents_exit_codes(capsys):
    with pytest.raises(SystemExit) as exc:
        run_cli(["register", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--out", "--voxel-size", "--k", "--graph", "--sync", "--seed"):
        assert opt in out
    assert "Exit code 0" in " ".join(out.split()) and "3:" in out


def test_register_orients_normals_unless_told_not_to():
    from mdgd_pyg.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["register", "a.ply", "--out", "o"]).orient_normals is True
    assert parse(["register", "a.ply", "--out", "o", "--orient-normals"]).orient_normals is True
    assert parse(["register", "a.ply", "--out", "o", "--no-orient-normals"]).orient_normals is False


def test_candidates_option_takes_all_auto_grow_or_a_count(capsys):
    from mdgd_pyg.cli import build_parser

    parse = build_parser().parse_args
    assert parse(["register", "a.ply", "--out", "o"]).candidates == "auto"
    assert parse(["register", "a.ply", "--out", "o", "--candidates", "all"]).candidates == "all"
    assert parse(["register", "a.ply", "--out", "o", "--candidates", "25"]).candidates == 25
    assert parse(["register", "a.ply", "--out", "o", "--candidates", "grow"]).candidates == "grow"
    for bad in ("0", "many"):
        with pytest.raises(SystemExit):
            parse(["register", "a.ply", "--out", "o", "--candidates", bad])
        assert "--candidates" in capsys.readouterr().err


def test_register_needs_out(tmp_path, capsys):
    assert run_cli(["register", str(tmp_path / "x.ply")]) == 2
    assert "--out" in capsys.readouterr().err


def test_register_folder_writes_all_outputs(tmp_path, capsys):
    scans, gt = box_scans(1)
    folder = tmp_path / "scans"
    folder.mkdir()
    for k, s in enumerate(scans):
        np.save(folder / f"s{k}.npy", s)
    (folder / "notes.md").write_text("not a scan: ignored when a folder is given")
    out = tmp_path / "result"
    code = run_cli(["register", str(folder), "--out", str(out), "--voxel-size", "0.05", "--max-keypoints", "1000",
                    "--quiet", "--k", "2", "--graph", "sparse", "--sync", "hr-irls"])  # normals oriented by default
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUT_FILES)
    assert "registered 3/3 scans" in cap.out and str(out) in cap.out
    rep = json.loads((out / "report.json").read_text())
    assert [s["name"] for s in rep["scans"]] == ["s0.npy", "s1.npy", "s2.npy"]
    from mdgd_pyg.io.poses import read_poses_json
    from mdgd_pyg.metrics import relative_errors

    poses = read_poses_json(out / "poses.json")
    re, _ = relative_errors(np.stack([poses[f"s{k}.npy"] for k in range(3)]), gt)
    assert np.all(re < 1.0)


def test_register_unknown_sync_method_is_one_line_error(tmp_path, capsys):
    scans, _ = box_scans(1)
    for k, s in enumerate(scans[:2]):
        np.save(tmp_path / f"s{k}.npy", s)
    code = run_cli(["register", str(tmp_path / "s0.npy"), str(tmp_path / "s1.npy"), "--out", str(tmp_path / "o"),
                    "--sync", "no-such-method", "--voxel-size", "0.05", "--max-keypoints", "500", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert len([ln for ln in err.splitlines() if "error:" in ln]) == 1 and "no-such-method" in err


@pytest.mark.slow
def test_demo_runs_and_reports_accuracy(tmp_path, capsys):
    out = tmp_path / "demo"
    code = run_cli(["demo", "--out", str(out), "--quiet", "--max-keypoints", "2000"])
    cap = capsys.readouterr()
    assert code == 0, cap.err
    assert "accuracy over all 28 scan pairs" in cap.out
    assert "rotation error" in cap.out and "within 5 deg" in cap.out
    line = next(ln for ln in cap.out.splitlines() if "within 5 deg" in ln)
    assert line.strip().endswith("100%"), line
    assert (out / "overview.png").is_file() and (out / "poses.json").is_file()


# ---------------------------------------------------------------------------------------------------------------
# Fixed costs: nothing heavy before the arguments are parsed
def test_graph_choices_match_the_pipeline():
    from mdgd_pyg.commands.register import GRAPH_CHOICES
    from mdgd_pyg.pipeline import GRAPH_MODES

    assert set(GRAPH_CHOICES) == set(GRAPH_MODES)


def test_building_the_parser_imports_nothing_heavy():
    # A fresh interpreter: this test process has torch loaded already.
    code = ("import sys; import mdgd_pyg.cli as c; c.build_parser().parse_args(['register', 'a.ply', '--out', 'o']); "
            "heavy = [m for m in ('torch', 'torch_geometric', 'open3d', 'matplotlib', 'scipy') if m in sys.modules]; "
            "print(','.join(heavy))")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT,
                          timeout=120, check=True)
    assert proc.stdout.strip() == "", f"imported before parsing: {proc.stdout.strip()}"


def test_pose_graph_is_still_importable_from_the_package():
    from mdgd_pyg import PoseGraph
    from mdgd_pyg.data.pose_graph import PoseGraph as Direct

    assert PoseGraph is Direct


# ---------------------------------------------------------------------------------------------------------------
# An unwritable --out is refused first
@pytest.mark.parametrize("command", ["register", "demo"])
def test_unwritable_out_is_refused_before_any_work(tmp_path, capsys, monkeypatch, command):
    import mdgd_pyg.io.scans
    import mdgd_pyg.pipeline

    def must_not_run(*args, **kwargs):
        raise AssertionError("work was done before --out was checked")

    monkeypatch.setattr(mdgd_pyg.pipeline, "register_scans", must_not_run)
    monkeypatch.setattr(mdgd_pyg.io.scans, "read_scan", must_not_run)
    monkeypatch.setattr(mdgd_pyg.io.scans, "read_scan_data", must_not_run)
    blocker = tmp_path / "a_file"
    blocker.write_text("a regular file where a folder should be")
    scan = tmp_path / "s0.npy"
    np.save(scan, np.zeros((20, 3)))
    argv = [command] + ([str(scan), str(scan)] if command == "register" else [])
    for out in (blocker / "result", blocker):  # under a file, and the file itself
        code = run_cli(argv + ["--out", str(out), "--quiet"])
        err = capsys.readouterr().err
        assert code == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"mdgd {command}: error: --out") and "file" in lines[0], err
    assert not (blocker.parent / "result").exists()


def test_check_out_dir_accepts_new_and_existing_folders(tmp_path):
    from mdgd_pyg.commands import check_out_dir

    check_out_dir(tmp_path)  # exists
    check_out_dir(tmp_path / "new" / "deeper")  # created later by the writer
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # the probe leaves nothing behind


def test_a_folder_expands_in_natural_order(tmp_path):
    from mdgd_pyg.commands.register import expand_inputs

    for name in ("full12.pcd", "full3.pcd", "full0.pcd", "notes.md", "Full100.pcd"):
        (tmp_path / name).write_text("")
    assert [p.name for p in expand_inputs([tmp_path])] == ["full0.pcd", "full3.pcd", "full12.pcd", "Full100.pcd"]


def test_summary_names_the_re_voted_pairs(tmp_path, capsys):
    from dataclasses import replace

    from mdgd_pyg.commands.register import print_summary
    from mdgd_pyg.pipeline import register_scans

    scans, _ = box_scans(0)
    result = register_scans(scans, progress=False, fine="off")
    print_summary(result, [], tmp_path)
    assert "re-voted" not in capsys.readouterr().out
    k = next(n for n, p in enumerate(result.pairs) if p.T_ij is not None)
    result.pairs[k] = replace(result.pairs[k], revoted=True)  # as revote_conflicts marks one (docs/method.md §23)
    print_summary(result, [], tmp_path)
    p = result.pairs[k]
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "re-voted" in ln)
    assert "1 pair(s)" in line and f"{result.names[p.i]}-{result.names[p.j]}" in line
    assert result.pairs[k].as_dict()["revoted"] is True


def test_summary_names_the_ground_searched_pairs(tmp_path, capsys):
    from dataclasses import replace

    from mdgd_pyg.commands.register import print_summary
    from mdgd_pyg.pipeline import register_scans

    scans, _ = box_scans(0)
    result = register_scans(scans, progress=False, fine="off")
    print_summary(result, [], tmp_path)
    assert "ground-plane search" not in capsys.readouterr().out
    k = next(n for n, p in enumerate(result.pairs) if p.T_ij is not None and p.flag == "")
    result.pairs[k] = replace(result.pairs[k], ground_searched=True)  # as ground_search_bridges marks one (§24)
    print_summary(result, [], tmp_path)
    p = result.pairs[k]
    line = next(ln for ln in capsys.readouterr().out.splitlines() if "ground-plane search" in ln)
    assert "1 pair(s)" in line and f"{result.names[p.i]}-{result.names[p.j]}" in line
    assert result.pairs[k].as_dict()["ground_searched"] is True


@pytest.mark.parametrize("value, expected", [(None, True), ("off", False), ("on", True)])
def test_ground_search_flag_reaches_the_pipeline(tmp_path, monkeypatch, value, expected):
    import mdgd_pyg.pipeline

    seen = {}

    class Stop(Exception):
        pass

    def spy(*args, **kwargs):
        seen.update(kwargs)
        raise Stop

    monkeypatch.setattr(mdgd_pyg.pipeline, "register_scans", spy)
    scan = tmp_path / "s0.npy"
    np.save(scan, np.random.default_rng(0).normal(size=(50, 3)))
    argv = ["register", str(scan), str(scan), "--out", str(tmp_path / "out"), "--quiet"]
    with pytest.raises(Stop):
        run_cli(argv + ([] if value is None else ["--ground-search", value]))
    assert seen["ground_search"] is expected
