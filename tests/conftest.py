"""Shared test fixtures: the default hand, neck and paper parameters."""
import os

os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def hand():
    from vpcalib.core.hand import hand_from_length

    return hand_from_length()


@pytest.fixture(scope="session")
def neck():
    from vpcalib.core.neck import NeckGeometry

    return NeckGeometry()


@pytest.fixture(scope="session")
def paper_params():
    from vpcalib.core.params import paper

    return paper()


@pytest.fixture(scope="session")
def builtin_library():
    from vpcalib.core.chords import load_library

    return load_library("builtin")


@pytest.fixture(scope="session")
def shared_dir():
    from pathlib import Path

    d = Path(__file__).resolve().parent.parent.parent / "shared"
    # the real photos are the judge: a checkout without them fails the tests
    # that need them rather than skipping them (a skip would hide a failure)
    if not (d / "data" / "real").is_dir():
        pytest.fail(f"{d / 'data' / 'real'} not found: the real-photo tests need ../shared next to the checkout")
    return d


@pytest.fixture(scope="session")
def guitar_photos(shared_dir):
    """``(folder, neck_points document)``: the 60 real guitar photos of ``../shared/data/real``
    with their marked fingertips, frets and strings (read once a session)."""
    from vpcalib.photos.neck_csv import read_csv_folder

    d = shared_dir / "data" / "real" / "guitar-photos"
    return d, read_csv_folder(d)


@pytest.fixture(scope="session")
def calibrated_player():
    """``calibrated_player(seed, fit=("C", "G"), hold=("Am", "Em"))``: the
    synthetic player ``random_player(seed)`` measured and calibrated
    (:func:`vpcalib.posterior.synthetic.synthetic_calibration`), built once per
    session and shared by every test that asks for the same one (results are
    frozen, so sharing cannot leak state between tests)."""
    from vpcalib.core.player import random_player
    from vpcalib.posterior.synthetic import synthetic_calibration

    cache = {}

    def get(seed: int, fit=("C", "G"), hold=("Am", "Em")):
        key = (seed, tuple(fit), tuple(hold))
        if key not in cache:
            cache[key] = synthetic_calibration(random_player(seed), list(fit), list(hold), seed=seed)
        return cache[key]

    return get


#: Test files that take minutes, longest first (measured: `--durations` of a cold
#: run). Run first, so that the pytest-xdist workers of scripts/test.sh (a file
#: per worker) do not end with one long file running alone.
LONG_FILES = ("test_workers.py", "test_study.py", "test_demo.py", "test_coverage.py", "test_posterior.py",
              "test_voicing.py", "test_logprob.py", "test_warmup.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    # stable: within a file, and among the other files, collection order is kept
    items.sort(key=lambda it: rank.get(it.path.name, len(LONG_FILES)))


@pytest.fixture
def locked_by_another_process():
    """``with locked_by_another_process(out) as pid:`` -- ``core.io.output_lock(out)`` held by a
    child process (as a running `vpcalib` would), killed on leaving."""
    import contextlib
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    hold = ("import sys, time; from vpcalib.core.io import output_lock\n"
            "with output_lock(sys.argv[1]):\n    print('locked', flush=True); time.sleep(120)")

    @contextlib.contextmanager
    def held(out):
        p = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE, text=True,
                             env=dict(os.environ, PYTHONPATH=str(root)))
        try:
            assert p.stdout.readline().strip() == "locked"
            yield p.pid
        finally:
            p.kill()
            p.wait()

    return held
