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

    return Path(__file__).resolve().parent.parent.parent / "shared"
