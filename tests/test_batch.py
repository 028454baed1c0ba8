"""One batch padding (vpcalib.core.batch): bucket sizes, padding, and results
that do not depend on the padding."""
import numpy as np
import pytest

from vpcalib.core.batch import bucket_size, chunk_starts, pad_array, pad_rows
from vpcalib.core.chords import BUILTIN_PATH, load_library, select
from vpcalib.core.params import paper
from vpcalib.core.table import build_table


def test_bucket_sizes_are_few_and_cover_the_batch():
    assert [bucket_size(n, 8) for n in (1, 8, 9, 16, 17, 49)] == [8, 8, 16, 16, 32, 64]
    assert bucket_size(300, 16, cap=256) == 256
    assert len({bucket_size(n, 8, 64) for n in range(1, 1000)}) == 4
    with pytest.raises(ValueError):
        bucket_size(0)


def test_padding_repeats_the_last_row():
    assert pad_rows([1, 2], 4) == [1, 2, 2, 2]
    x = np.arange(6).reshape(3, 2)
    np.testing.assert_array_equal(pad_array(x, 5)[3:], [[4, 5], [4, 5]])
    assert pad_array(x, 3) is x
    assert list(chunk_starts(10, 4)) == [0, 4, 8]
    with pytest.raises(ValueError):
        pad_rows([1, 2, 3], 2)


def test_table_rows_do_not_depend_on_the_batch_they_were_padded_in():
    lib = load_library(BUILTIN_PATH)
    few = build_table(select(lib, ["C", "D", "Em"]), paper())        # padded to 8
    many = build_table(lib[:20], paper())                             # padded to 32
    by_id = {p["id"]: p for p in many["positions"]}
    for p in few["positions"]:
        if p["id"] in by_id:
            np.testing.assert_array_equal(p["a"], by_id[p["id"]]["a"])
    assert all(p["id"] in by_id for p in few["positions"])


def test_a_few_chords_are_solved_in_the_tables_batch_each_analysed_once(monkeypatch):
    """calibrate's usability check runs the solver program a library's table compiles (BATCH rows)
    for its few chords: the padding is the solver's (min_batch), the chords are analysed and
    reported once each (they were copied to BATCH positions, ~60 duplicate entries built)."""
    from types import SimpleNamespace

    from vpcalib.calibration import sanity
    from vpcalib.core import aot
    from vpcalib.core import table as tmod
    from vpcalib.core.hand import hand_from_length

    analysed, batches = [], []
    real_analyse, real_call = tmod.analyse, aot.call
    monkeypatch.setattr(tmod, "analyse", lambda p, neck: analysed.append(p.id) or real_analyse(p, neck))

    def call(fn, params, targets, hand, **kw):
        batches.append(np.asarray(targets.press).shape[0])
        return real_call(fn, params, targets, hand, **kw)

    monkeypatch.setattr(aot, "call", call)
    positions = select(load_library(BUILTIN_PATH), ["C", "G", "Am"])
    ids = [p.id for p in positions]
    fit = SimpleNamespace(params=paper(), problem=SimpleNamespace(hand=hand_from_length()))
    assert sanity.unpressed_chords(fit, positions) == []
    assert analysed == ids and batches == [tmod.BATCH]
    analysed.clear(), batches.clear()
    tab = build_table(positions, paper(), min_batch=tmod.BATCH)
    assert [e["id"] for e in tab["positions"]] == ids and tab["summary"]["total"] == len(ids)
    assert analysed == ids and batches == [tmod.BATCH]
