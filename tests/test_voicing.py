"""`vpcalib voicing` (issue 23): which position of each chord, by dynamic programming.

* the DP's plan equals brute force over every position combination, cost included;
* a player with a weak little finger gets a plan that uses the little finger less;
* a chord the library lacks, or whose positions are all unreachable/invalid, is a
  clear error naming it; unreachable positions are excluded with their reason;
* ``vpcalib animate --plan`` plays the planned positions.
"""
import itertools
import json

import numpy as np
import pytest

from vpcalib.cli.main import main
from vpcalib.core.chords import load_library
from vpcalib.core.energy import energy_f
from vpcalib.core.errors import InputError
from vpcalib.core.io import read_json, write_json
from vpcalib.core.params import paper
from vpcalib.motion.animate import evaluate, paper_motion, parse_progression, transition
from vpcalib.voicing.cost import (
    DEFAULT_WEIGHTS,
    VoicingConfig,
    change_cost,
    finger_change,
    load_config,
    pair_table,
    pose_of,
    transition_features,
)
from vpcalib.voicing.plan import brute_force, plan_cost, plan_voicings, progression_from_plan, viterbi

#: Every chord here has two positions in the built-in library: 2^5 = 32 plans.
BRUTE = "A:1 G7:1 Am:1 G:1 C:1"
#: A@1 (E-shape barre, little finger) is the paper player's choice for A here.
LITTLE = "A:1 G7:1 A:1 B7:1"


def weak_little_finger():
    """The paper's parameters with gamma on the little finger's flexion joints x100."""
    p = paper()
    g = np.asarray(p.gamma).copy()
    g[4, 1:] *= 100.0
    return p.replace(gamma=g)


def uses_little(entry_or_step) -> bool:
    return 4 in entry_or_step["fingers"]


@pytest.fixture(scope="module")
def lib():
    return load_library("builtin")


@pytest.fixture(scope="module")
def brute_plan(lib):
    return plan_voicings(parse_progression(BRUTE), lib, paper())


@pytest.fixture(scope="module")
def little_plans(lib):
    prog = parse_progression(LITTLE)
    return plan_voicings(prog, lib, paper()), plan_voicings(prog, lib, weak_little_finger())


def _run(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


# --------------------------------------------------------------------------- dynamic programming

@pytest.mark.parametrize("seed", range(6))
def test_viterbi_equals_brute_force_on_random_costs(seed):
    rng = np.random.default_rng(seed)
    n = rng.integers(1, 5, size=6)
    unary = [rng.uniform(0, 10, k) for k in n]
    pairwise = [rng.uniform(0, 10, (a, b)) for a, b in itertools.pairwise(n)]
    v = viterbi(unary, pairwise)
    path, cost = brute_force(unary, pairwise)
    assert v.path == path
    assert v.cost == pytest.approx(cost, rel=1e-12)
    # F_k + B_k is the best plan through each candidate (brute force per step)
    for k in range(len(n)):
        for i in range(n[k]):
            best = min(plan_cost(p, unary, pairwise)
                       for p in itertools.product(*(range(m) for m in n)) if p[k] == i)
            assert v.through[k][i] == pytest.approx(best, rel=1e-12)


def test_plan_equals_brute_force_on_the_builtin_library(brute_plan):
    r = brute_plan
    assert [len(s) for s in r.steps] == [2, 2, 2, 2, 2]
    path, cost = brute_force(r.unary, r.pairwise)
    assert r.viterbi.path == path
    assert r.doc["total_cost"] == pytest.approx(cost, rel=1e-12)
    assert r.doc["positions"] == [r.steps[k][i] for k, i in enumerate(path)]
    # the plan is not trivially "first position everywhere"
    assert any(i != 0 for i in path), r.doc["positions"]
    # the document's pieces add up to the total
    steps = r.doc["steps"]
    total = sum(s["shape_cost"] for s in steps) + sum(s["change_to_next"]["cost"] for s in steps[:-1])
    assert total == pytest.approx(r.doc["total_cost"], rel=1e-12)
    for s in steps:
        assert s["plan_cost_through"] == pytest.approx(cost, rel=1e-12)
        ru = s["runner_up"]
        forced = min(plan_cost(p, r.unary, r.pairwise)
                     for p in itertools.product(*(range(len(u)) for u in r.unary))
                     if r.steps[s["index"]][p[s["index"]]] == ru["position"])
        assert ru["position"] != s["position"]
        assert ru["plan_cost"] == pytest.approx(forced, rel=1e-12)
        assert ru["extra_cost"] == pytest.approx(forced - cost, abs=1e-9)


def test_without_change_costs_each_chord_takes_its_easiest_shape(lib, brute_plan):
    w = {k: (v if k in ("energy_f", "press", "barre", "palm_prior") else 0.0) for k, v in DEFAULT_WEIGHTS.items()}
    r = plan_voicings(parse_progression(BRUTE), lib, paper(), config=VoicingConfig(weights=w))
    assert r.viterbi.path == tuple(int(np.argmin(u)) for u in r.unary)
    assert r.doc["change_cost"] == 0.0 and r.doc["positions"][0] == "A"
    # with the default weights the changes matter: the barre A@1 slides to G7@1
    assert brute_plan.doc["positions"][:2] == ["A@1", "G7@1"]
    assert brute_plan.doc["steps"][0]["change_to_next"]["guides"] == [1, 2, 3]


def test_plan_document_validates(tmp_path, brute_plan):
    p = write_json(tmp_path / "plan.json", brute_plan.doc, "voicing_plan")
    doc = read_json(p, "voicing_plan")
    assert doc["format"] == "vpcalib.voicing_plan" and doc["version"] == 1
    assert [c["chord"] for c in doc["chords"]] == ["A", "G7", "Am", "G", "C"]
    assert doc["config"]["weights"] == DEFAULT_WEIGHTS


# --------------------------------------------------------------------------- costs

def test_transition_features_follow_the_hermite_path(brute_plan):
    ents = {e["id"]: e for e in brute_plan.table["positions"]}
    params = paper()
    (a0, p0), (a1, p1) = pose_of(ents["A"]), pose_of(ents["G7@1"])
    f = transition_features(np.stack([a0, a0]), np.stack([a1, a0]), np.stack([p0, p0]),
                            np.stack([p1, p0]), params, paper_motion(), samples=33)
    # reference: the motion module's path, sampled here
    tr = transition(a0, a1, p0, p1, params, paper_motion())
    t = np.linspace(0, 1, 33)
    path = np.clip(np.asarray(evaluate(tr.coef_a, t)), 0, 1)
    ef = np.array([float(energy_f(x, params)) for x in path])
    travel = np.sum(np.linalg.norm((path[1:] - path[:-1]).reshape(32, -1), axis=1))
    assert f.travel[0] == pytest.approx(travel, rel=1e-9)
    assert f.travel[0] >= np.linalg.norm(a1 - a0) - 1e-12          # a path is no shorter than its chord
    assert f.peak_energy_f[0] == pytest.approx(ef.max(), rel=1e-9)
    assert f.energy_rise[0] == pytest.approx(max(ef.max() - max(ef[0], ef[-1]), 0.0), abs=1e-9)
    x = np.asarray(evaluate(tr.coef_palm, t))[:, 0]
    assert f.palm_mm[0] == pytest.approx(np.abs(np.diff(x)).sum(), rel=1e-9)
    assert f.palm_mm[0] > 30.0                                    # fret 2 to fret 3-5: the hand moves
    # from a shape to itself the palm stays; the paper's φ₀ still relaxes the fingers on the way
    assert f.palm_mm[1] == pytest.approx(0, abs=1e-9) and f.travel[1] > 0.1
    assert f.energy_rise[1] == pytest.approx(0, abs=1e-9)
    # ... but for the plan, playing the same position again is holding it: free
    feats = pair_table([("A", "A"), ("A", "G7@1")], ents, params, VoicingConfig())
    assert change_cost(feats[("A", "A")], 0.25, DEFAULT_WEIGHTS) == 0.0
    assert feats[("A", "A")]["pivots"] == [1, 2, 3]
    assert feats[("A", "G7@1")]["travel"] == pytest.approx(travel, rel=1e-9)
    assert change_cost(feats[("A", "G7@1")], 0.25, DEFAULT_WEIGHTS) > 10.0


def test_pivot_and_guide_fingers(brute_plan, little_plans):
    ents = {e["id"]: e for r in (brute_plan, little_plans[0]) for e in r.table["positions"]}
    # Am (x02210) -> C (x32010): index stays on the B string, fret 1; middle stays on fret 2 (D string)
    fc = finger_change(ents["Am"], ents["C"])
    assert fc.pivots == (1, 2) and fc.lifted == (3,)
    # A@1 (E-shape barre at 5) -> G7@1 (E-shape barre at 3): barre and fingers 2, 3 slide
    fc = finger_change(ents["A@1"], ents["G7@1"])
    assert fc.pivots == () and fc.guides == (1, 2, 3) and fc.lifted == ()
    # G (320003) -> A (x02220): nothing stays
    assert finger_change(ents["G"], ents["A"]).lifted == (1, 2, 3)


def test_config_overrides_and_rejects_unknown_weights(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"format": "vpcalib.voicing_config", "version": 1,
                             "weights": {"palm_mm": 1.0}, "samples": 9}))
    cfg = load_config(p)
    assert cfg.weights["palm_mm"] == 1.0 and cfg.weights["travel"] == DEFAULT_WEIGHTS["travel"]
    assert cfg.samples == 9
    p.write_text(json.dumps({"weights": {"palm": 1.0}}))
    with pytest.raises(InputError) as e:
        load_config(p)
    assert "palm" in str(e.value) and "c.json" in str(e.value)


# --------------------------------------------------------------------------- two players

def test_weak_little_finger_uses_it_less(little_plans):
    normal, weak = little_plans
    pn, pw = normal.doc["positions"], weak.doc["positions"]
    assert pn != pw
    assert pn[0] == pn[2] == "A@1"          # E-shape barre with the little finger
    assert pw[0] == pw[2] == "A"            # open A: index, middle, ring
    n_little = [sum(uses_little(s) for s in r.doc["steps"]) for r in little_plans]
    assert n_little[1] < n_little[0], n_little
    # the reason: the little finger's shapes got dearer for the weak player, the others barely
    cn = {c["id"]: c for ch in normal.doc["chords"] for c in ch["candidates"]}
    cw = {c["id"]: c for ch in weak.doc["chords"] for c in ch["candidates"]}
    assert cw["A@1"]["shape_cost"] - cn["A@1"]["shape_cost"] > 5.0
    assert abs(cw["A"]["shape_cost"] - cn["A"]["shape_cost"]) < 1.0
    assert weak.doc["steps"][0]["runner_up"]["position"] == "A@1"


# --------------------------------------------------------------------------- errors

def test_chord_missing_from_the_library_is_named(lib):
    with pytest.raises(InputError) as e:
        plan_voicings(parse_progression("C:1 Hm7:1"), lib, paper())
    assert "'Hm7'" in str(e.value) and "chord 2" in str(e.value)


def test_cli_missing_chord_is_one_line(tmp_path, capsys):
    code, _, err = _run(["voicing", "--progression", "C:1 Xq:1", "--out", str(tmp_path / "p.json"),
                         "--quiet"], capsys)
    assert code == 2 and "'Xq'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p.json").exists()


def test_unreachable_positions_are_excluded_with_their_reason(lib):
    # 0.5 mm: C (0.08 mm) and D (0.15 mm) reachable, their A-shape barres (0.73, 0.80 mm) not
    r = plan_voicings(parse_progression("C:1 D:1"), lib, paper(), tip_tolerance_mm=0.5)
    assert r.doc["positions"] == ["C", "D"]
    assert [s["n_candidates"] for s in r.doc["steps"]] == [1, 1]
    assert all(s["runner_up"] is None for s in r.doc["steps"])
    c_at1 = next(c for ch in r.doc["chords"] for c in ch["candidates"] if c["id"] == "C@1")
    assert c_at1["status"] == "unreachable" and "misses its target" in c_at1["message"]


def test_chord_with_only_unreachable_positions_is_named(lib):
    with pytest.raises(InputError) as e:
        # 0.2 mm: C (0.08 mm) is reachable, F's one position (0.25 mm) is not
        plan_voicings(parse_progression("C:1 F:1"), lib, paper(), tip_tolerance_mm=0.2)
    msg = str(e.value)
    assert "'F'" in msg and "no position this player can reach" in msg and "unreachable" in msg


def test_chord_with_only_invalid_positions_is_named(tmp_path, capsys):
    bad = {"frets": [-1, 3, 2, 0, 1, 0], "fingers": [1, 3, 2, 0, 1, 0], "baseFret": 1, "barres": []}
    good = {"frets": [-1, 3, 2, 0, 1, 0], "fingers": [0, 3, 2, 0, 1, 0], "baseFret": 1, "barres": []}
    lib = {"chords": {"C": [{"key": "C", "suffix": "major", "positions": [good]},
                            {"key": "C", "suffix": "weird", "positions": [bad]}]}}
    path = tmp_path / "lib.json"
    path.write_text(json.dumps(lib))
    code, _, err = _run(["voicing", "--progression", "C:1 Cweird:1", "--chords", str(path),
                         "--out", str(tmp_path / "p.json"), "--quiet"], capsys)
    assert code == 2 and "'Cweird'" in err and "invalid" in err and "muted string 6" in err
    assert len(err.strip().splitlines()) == 1


def test_posterior_is_refused_clearly(tmp_path, capsys):
    p = tmp_path / "posterior.json"
    p.write_text(json.dumps({"format": "vpcalib.posterior_summary", "version": 1}))
    code, _, err = _run(["voicing", "--progression", "C:1", "--params", str(p),
                         "--out", str(tmp_path / "p.json")], capsys)
    assert code == 2 and "posterior" in err and "not supported yet" in err
    assert len(err.strip().splitlines()) == 1


# --------------------------------------------------------------------------- animate --plan

def test_animate_follows_the_plan(tmp_path, capsys, little_plans):
    plan, table, frames = tmp_path / "plan.json", tmp_path / "t.json", tmp_path / "frames.json"
    code, out, err = _run(["voicing", "--progression", LITTLE, "--out", str(plan), "--table-out", str(table),
                           "--quiet"], capsys)
    assert code == 0, err
    doc = read_json(plan, "voicing_plan")
    assert doc["positions"] == little_plans[0].doc["positions"] == ["A@1", "G7@1", "A@1", "B7@1"]
    assert "A@1 G7@1 A@1 B7@1" in out
    code, out, err = _run(["animate", "--table", str(table), "--plan", str(plan), "--no-video",
                           "--fps", "8", "--frames-out", str(frames)], capsys)
    assert code == 0, err
    fr = read_json(frames, "frames")
    assert [c["chord"] for c in fr["progression"]] == doc["positions"]
    ents = {e["id"]: e for e in read_json(table, "pose_table")["positions"]}
    held = {}
    for f in fr["frames"]:
        if f["phase"] == "hold":
            held.setdefault(f["chord"], []).append(np.asarray(f["a"]))
    assert set(held) == set(doc["positions"])
    for cid, shapes in held.items():
        for a in shapes:
            np.testing.assert_allclose(a, ents[cid]["a"], atol=1e-8)
    # the open A is a different shape: the frames really are the planned positions
    assert np.abs(np.asarray(ents["A@1"]["a"]) - np.asarray(ents["A"]["a"])).max() > 0.05
    # --progression then only sets the timing, and must name the plan's chords
    prog = progression_from_plan(doc, parse_progression("A:2 G7:1 A:1 B7:3"))
    assert prog.chords == tuple(doc["positions"]) and prog.items[0].duration_s == 2.0
    with pytest.raises(InputError):
        progression_from_plan(doc, parse_progression("A:2 G:1 A:1 B7:3"))
    code, _, err = _run(["animate", "--table", str(table), "--no-video"], capsys)
    assert code == 2 and "--plan" in err
