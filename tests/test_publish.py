"""Outputs appear only on success: staged report folder, stale temporaries (issue 21)."""
import os
import subprocess
import sys

import numpy as np
import pytest

from vpcalib.core.io import publish_tree, remove_stale_staging, staging_dir, write_json
from vpcalib.report import build as R


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _measurements(n=3, seed=0):
    rng = np.random.default_rng(seed)
    photos = []
    for k in range(n):
        px = 300 + 40 * rng.random((21, 2))
        obs = px + rng.normal(0, 1.0, px.shape)
        res = np.linalg.norm(obs - px, axis=1)
        photos.append({"image": f"p{k}.png", "chord": ["C", "G", "Am"][k % 3], "status": "ok",
                       "a": rng.uniform(0.2, 0.8, (5, 4)).tolist(), "a_cov": np.eye(20).tolist(),
                       "landmarks_px": px.tolist(), "observed_px": obs.tolist(),
                       "residuals_px": res.tolist(), "reproj_rms_px": float(np.sqrt(np.mean(res ** 2)))})
    return {"format": "vpcalib.measurements", "version": 1, "photos": photos}


def _tree(root):
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else None) for p in sorted(root.rglob("*"))}


@pytest.fixture()
def meas(tmp_path):
    p = tmp_path / "measurements.json"
    write_json(p, _measurements(), "measurements")
    return p


def test_report_is_published_whole_and_a_failing_run_keeps_the_old_one(tmp_path, meas, monkeypatch):
    out = tmp_path / "report"
    res = R.build_report(out, measurements=meas, embed=False)
    assert res.html == out / "report.html" and res.figures
    assert all(os.path.exists(f.png) and str(out) in f.png for f in res.figures)
    before = _tree(out)
    assert any(k.startswith("figures/") for k in before)

    def boom(*a, **k):
        raise KeyboardInterrupt        # killed (Ctrl-C) in the middle of the figures

    monkeypatch.setattr(R, "reprojection_residuals", boom)
    with pytest.raises(KeyboardInterrupt):
        R.build_report(out, measurements=meas, embed=False)
    assert _tree(out) == before                     # the older report, every figure, intact
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".report.")]   # no staging left


def test_report_with_a_bad_input_changes_nothing(tmp_path, meas):
    out = tmp_path / "report"
    R.build_report(out, measurements=meas)
    before = _tree(out)
    (tmp_path / "bad.h5").write_text("not HDF5")
    with pytest.raises(ValueError):
        R.build_report(out, measurements=meas, chain=tmp_path / "bad.h5")
    assert _tree(out) == before


def test_report_beside_other_files_keeps_them(tmp_path, meas):
    out = tmp_path / "mixed"
    (out / "figures").mkdir(parents=True)
    (out / "figures" / "99_stale.png").write_bytes(b"old")
    (out / "notes.txt").write_text("mine")
    R.build_report(out, measurements=meas)
    assert (out / "notes.txt").read_text() == "mine"
    assert not (out / "figures" / "99_stale.png").exists()      # figures/ is the new run's, whole
    assert (out / "report.html").exists() and (out / "report.pdf").exists()


def test_stale_staging_and_temporaries_of_dead_processes_are_removed(tmp_path):
    dead = _dead_pid()
    out = tmp_path / "set"
    stale = tmp_path / f".set.stage-{dead}-abc.synth"
    stale.mkdir()
    (stale / "chord_000.png").write_bytes(b"half")
    live = tmp_path / f".set.stage-{os.getppid()}-abc.synth"       # a live process: kept
    live.mkdir()
    assert remove_stale_staging(out) == [stale] and live.exists() and not stale.exists()

    t = tmp_path / "t.json"
    dead_tmp = tmp_path / f".t.json.{dead}-x1.tmp"
    live_tmp = tmp_path / f".t.json.{os.getppid()}-x2.tmp"        # a concurrent writer's
    dead_tmp.write_text("{")
    live_tmp.write_text("{")
    write_json(t, {"a": 1}, None)
    assert not dead_tmp.exists() and live_tmp.exists() and t.read_text().strip().startswith("{")


def test_publish_tree_moves_files_index_last_and_keeps_others(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("k")
    tmp = staging_dir(out, "x")
    (tmp / "sub").mkdir()
    (tmp / "sub" / "a.png").write_bytes(b"a")
    (tmp / "truth.json").write_text("{}")
    publish_tree(tmp, out, last=("truth.json",))
    assert (out / "keep.txt").exists() and (out / "sub" / "a.png").exists() and (out / "truth.json").exists()
    assert not tmp.exists()


def test_a_published_folder_has_the_mode_of_a_plain_mkdir(tmp_path):
    """A staged output folder (mkdtemp: 0700) is published with the mode mkdir gives under the
    process's umask, as its files are (it came out private: drwx------)."""
    out = tmp_path / "report"
    stage = staging_dir(out, "x")
    (stage / "a.txt").write_text("x")
    stage.rename(out)
    umask = os.umask(0o022)
    os.umask(umask)
    plain = tmp_path / "plain"
    plain.mkdir()
    assert (out.stat().st_mode & 0o777) == (plain.stat().st_mode & 0o777) == 0o777 & ~umask


def test_output_lock_refuses_a_second_writer_and_frees_with_its_process(tmp_path):
    """Two `vpcalib sample` runs into one new chain both said "wrote" and one chain was lost:
    the chain file's lock refuses a second writer (another process, naming the holder) and is
    free again when the holder ends, even killed; the output's folder may not exist yet."""
    import socket
    import subprocess
    import sys

    from vpcalib.core.errors import InputError
    from vpcalib.core.io import output_lock

    out = tmp_path / "new" / "post.h5"                      # a folder to come
    lock = out.with_name(".post.h5.lock")
    hold = ("import sys, time; from vpcalib.core.io import output_lock\n"
            "with output_lock(sys.argv[1]):\n    print('locked', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        assert lock.read_text() == f"{p.pid}@{socket.gethostname()}"
        with pytest.raises(InputError, match=f"another vpcalib process \\({p.pid}@.*\\) is writing this chain"):
            with output_lock(out, "this chain"):
                pass
    finally:
        p.kill()
        p.wait()
    with output_lock(out, "this chain"):                     # a killed holder's lock is free
        assert lock.read_text() == f"{os.getpid()}@{socket.gethostname()}"
    assert not lock.exists()                                 # a run that ends removes its lock file


def test_a_lock_file_replaced_meanwhile_is_not_removed_by_the_holder(tmp_path):
    """The holder removes the lock file it locked, not another one at that name (a second run's,
    after the first one's was deleted by hand)."""
    from vpcalib.core.io import output_lock

    out = tmp_path / "t.json"
    lock = out.with_name(".t.json.lock")
    with output_lock(out):
        lock.unlink()
        lock.write_text("another run")
    assert lock.read_text() == "another run"


def test_output_lock_of_the_current_folder(tmp_path, monkeypatch):
    """`vpcalib report --out .` locks the folder by its own name (Path('.') has none)."""
    from vpcalib.core.io import output_lock

    monkeypatch.chdir(tmp_path / ".")
    (tmp_path / "sub").mkdir()
    for out in (".", "sub/.."):
        with output_lock(out, "this report"):
            assert (tmp_path.parent / f".{tmp_path.name}.lock").exists()
    assert not (tmp_path.parent / f".{tmp_path.name}.lock").exists()
