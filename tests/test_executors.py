"""Every executor runs the pipeline's jobs to the same poses as the in-process run (the jobs are pure and set their
own threads); a job whose worker dies is retried once. The Ray and Dask tests start and stop their own local
2-worker clusters."""

from __future__ import annotations

import numpy as np
import pytest
from executor_jobs import die_once
from test_pipeline import box_scans

from mdgd_pyg.executors import LocalExecutor, make_executor
from mdgd_pyg.pipeline import register_scans

FAST = dict(voxel_size=0.05, max_keypoints=1000, progress=False)


@pytest.fixture(scope="module")
def serial():
    scans, _ = box_scans()
    return scans, register_scans(scans, **FAST)


def _same(a, b) -> None:
    assert np.abs(a.poses - b.poses).max() < 1e-9
    assert [(p.flag, p.n_inliers) for p in a.pairs] == [(p.flag, p.n_inliers) for p in b.pairs]


@pytest.mark.parametrize("spec", ["local:2", "ray", "dask"])
def test_executor_gives_the_serial_poses(serial, spec):
    if spec != "local:2":
        pytest.importorskip(spec, reason=f"{spec} is an optional extra (pip install -e '.[scale]')")
    scans, ref = serial
    with make_executor(spec, workers=2) as ex:
        _same(ref, register_scans(scans, executor=ex, **FAST))


def test_local_executor_retries_the_jobs_of_a_lost_worker(tmp_path):
    with LocalExecutor(2) as ex:
        out = ex.map(die_once, [str(tmp_path / "marker")] * 6, range(6))
    assert out == [x * x for x in range(6)] and (tmp_path / "marker").exists()


def test_make_executor_parses_the_cli_values():
    assert make_executor(None) is None and make_executor("serial") is None
    ex = make_executor("local:3")
    assert isinstance(ex, LocalExecutor) and ex.workers == 3
    with pytest.raises(ValueError, match="unknown executor"):
        make_executor("slurm")


def test_auto_executor_is_serial_for_few_scans_and_a_local_pool_for_many(monkeypatch):
    from mdgd_pyg.executors import AUTO_LOCAL_SCANS

    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert make_executor("auto", n_scans=AUTO_LOCAL_SCANS - 1) is None
    assert make_executor("auto") is None  # unknown size: serial
    many = make_executor("auto", n_scans=AUTO_LOCAL_SCANS)
    assert isinstance(many, LocalExecutor) and many.workers == 2
    monkeypatch.setattr("os.cpu_count", lambda: 1)
    assert make_executor("auto", n_scans=10 * AUTO_LOCAL_SCANS) is None  # one core: nothing to gain


def test_cli_refuses_an_unknown_executor_in_one_line(tmp_path, capsys):
    from mdgd_pyg.cli import main

    scans, _ = box_scans()
    for k, s in enumerate(scans[:2]):
        np.save(tmp_path / f"s{k}.npy", s)
    code = main(["register", str(tmp_path / "s0.npy"), str(tmp_path / "s1.npy"), "--out", str(tmp_path / "o"),
                 "--executor", "slurm", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "unknown executor" in err and "Traceback" not in err
