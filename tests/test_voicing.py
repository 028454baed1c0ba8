"""`vpcalib voicing` (issue 23): which position of each chord, by dynamic programming.

* the DP's plan equals brute force over every position combination, cost included;
* a player with a weak little finger gets a plan that uses the little finger less;
* a chord the library lacks, or whose positions are all unreachable/invalid, is a
  clear error naming it; unreachable positions are excluded with their reason;
* ``vpcalib animate --plan`` plays the planned positions;
* with posterior draws the plan is the Viterbi plan of the mean cost tables (the
  least expected cost), and each step says how often each candidate wins;
* ``vpcalib table --score`` ranks each chord's positions by their shape cost.
"""
import itertools
import json

import numpy as np
import pytest

from vpcalib.calibration import result_document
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
    shape_cost,
    transition_features,
)
from vpcalib.voicing.expected import plan_voicings_posterior, stack_params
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


def test_bad_posterior_is_one_line(tmp_path, capsys):
    p = tmp_path / "posterior.json"
    p.write_text(json.dumps({"format": "vpcalib.posterior_summary", "version": 1}))
    code, _, err = _run(["voicing", "--progression", "C:1", "--params", str(p),
                         "--out", str(tmp_path / "p.json")], capsys)
    assert code == 2 and "posterior.json" in err and len(err.strip().splitlines()) == 1
    code, _, err = _run(["voicing", "--progression", "C:1", "--params", str(p), "--hand-length-mm", "180",
                         "--out", str(tmp_path / "p.json")], capsys)
    assert code == 2 and "calibrated hand" in err and len(err.strip().splitlines()) == 1
    code, _, err = _run(["voicing", "--progression", "C:1", "--params", str(p), "--draws", "0",
                         "--out", str(tmp_path / "p.json")], capsys)
    assert code == 2 and "--draws" in err
    assert not (tmp_path / "p.json").exists()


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


# --------------------------------------------------------------------------- with a posterior
#
# A real posterior needs a calibration (about 70 s here) and a sampling run
# (about 200 s with compilation): the tests below use hand-made draws through
# the Python API (the CLI path, with a real posterior, is the slow test at the end).

#: Hand-made "posterior": the paper parameters with gamma and alpha scaled by
#: log-normal factors (sd 0.3), so that the little-finger barre A@1 and the open
#: A trade places from draw to draw.
N_DRAWS = 12


def scattered_draws(n=N_DRAWS, seed=0):
    p = paper()
    rng = np.random.default_rng(seed)
    return [p.replace(gamma=np.asarray(p.gamma) * np.exp(rng.normal(0, 0.3, np.shape(p.gamma))),
                      alpha=np.asarray(p.alpha) * np.exp(rng.normal(0, 0.3, np.shape(p.alpha))))
            for _ in range(n)]


@pytest.fixture(scope="module")
def post_plan(lib):
    draws = scattered_draws()
    return draws, plan_voicings_posterior(parse_progression(LITTLE), lib, stack_params(draws), paper())


def test_posterior_plan_is_the_viterbi_plan_of_the_mean_costs(post_plan, tmp_path):
    draws, r = post_plan
    m = len(draws)
    assert [u.shape for u in r.unary_draws] == [(2, m)] * 4
    for u, ud in zip(r.unary, r.unary_draws):
        np.testing.assert_allclose(u, ud.mean(-1), rtol=1e-12)
    for p, pd in zip(r.pairwise, r.pairwise_draws):
        np.testing.assert_allclose(p, pd.mean(-1), rtol=1e-12)
    mean_vit = viterbi([u.mean(-1) for u in r.unary_draws], [p.mean(-1) for p in r.pairwise_draws])
    assert r.viterbi.path == mean_vit.path
    # the expected cost of a plan is its cost under the mean tables: brute force over E_m[C(x)]
    plans = list(itertools.product(*(range(len(s)) for s in r.steps)))
    expected = [np.mean([plan_cost(x, [u[:, k] for u in r.unary_draws], [p[:, :, k] for p in r.pairwise_draws])
                         for k in range(m)]) for x in plans]
    assert plans[int(np.argmin(expected))] == r.viterbi.path
    assert r.doc["total_cost"] == pytest.approx(min(expected), rel=1e-10)
    assert r.doc["posterior"]["expected_total_cost"] == pytest.approx(min(expected), rel=1e-10)
    assert r.doc["positions"] == [r.steps[k][i] for k, i in enumerate(r.viterbi.path)]
    # win fractions: per step they sum to 1 and count the per-draw Viterbi winners
    for k, st in enumerate(r.doc["steps"]):
        cands = st["posterior"]["candidates"]
        assert [c["position"] for c in cands] == r.steps[k]
        assert sum(c["win_fraction"] for c in cands) == pytest.approx(1.0, abs=1e-12)
        for i, c in enumerate(cands):
            wins = sum(viterbi([u[:, d] for u in r.unary_draws],
                               [p[:, :, d] for p in r.pairwise_draws]).path[k] == i for d in range(m))
            assert c["win_fraction"] == pytest.approx(wins / m, abs=1e-12)
            assert c["expected_shape_cost"] == pytest.approx(r.unary[k][i], rel=1e-12)
    # the draws disagree somewhere (else the test would show little)
    assert any(0 < c["win_fraction"] < 1 for st in r.doc["steps"] for c in st["posterior"]["candidates"])
    assert r.doc["posterior"]["n_draws"] == r.doc["posterior"]["n_draws_used"] == m
    write_json(tmp_path / "plan.json", r.doc, "voicing_plan")       # validates


def test_posterior_costs_per_draw_equal_the_plain_plan_at_that_draw(lib, post_plan):
    # the batched (draws x candidates, draws x pairs) costs are the unbatched ones of each draw
    draws, r = post_plan
    one = plan_voicings(parse_progression(LITTLE), lib, draws[3])
    assert one.steps == r.steps
    for u, ud in zip(one.unary, r.unary_draws):
        np.testing.assert_allclose(ud[:, 3], u, rtol=1e-6, atol=1e-6)
    for p, pd in zip(one.pairwise, r.pairwise_draws):
        np.testing.assert_allclose(pd[:, :, 3], p, rtol=1e-5, atol=1e-5)


def test_posterior_with_every_draw_at_theta_hat_is_the_theta_hat_plan(lib, little_plans):
    p = paper()
    r = plan_voicings_posterior(parse_progression(LITTLE), lib, stack_params([p] * N_DRAWS), p)
    base = little_plans[0]
    assert r.doc["positions"] == base.doc["positions"]
    assert r.doc["total_cost"] == pytest.approx(base.doc["total_cost"], rel=1e-6)
    for u, ub in zip(r.unary, base.unary):
        np.testing.assert_allclose(u, ub, rtol=1e-9)
    assert r.doc["posterior"]["plan_win_fraction"] == 1.0
    for st in r.doc["steps"]:
        win = {c["position"]: c["win_fraction"] for c in st["posterior"]["candidates"]}
        assert win[st["position"]] == 1.0 and sum(win.values()) == 1.0
        assert st["posterior"]["shape_cost_sd"] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.slow
def test_cli_plans_with_a_real_posterior(tmp_path, capsys, calibrated_player):
    syn = calibrated_player(3, ["C", "G"], ["Am", "Em"])
    write_json(tmp_path / "cal.json", result_document(syn.fit, syn.measurements, holdout_photos=syn.holdout),
               "calibration")
    assert main(["sample", str(tmp_path / "cal.json"), "--out", str(tmp_path / "post.h5"), "--steps", "60",
                 "--walkers", "6", "--warmup", "0", "--workers", "1", "--quiet"]) == 3   # not converged
    assert main(["summarize", str(tmp_path / "post.h5"), "--out", str(tmp_path / "post.json")]) == 3
    capsys.readouterr()
    code, out, err = _run(["voicing", "--progression", "C:1 G:1 Am:1 F:2", "--params", str(tmp_path / "post.json"),
                           "--draws", "8", "--out", str(tmp_path / "plan.json"), "--quiet"], capsys)
    assert code == 0, err
    doc = read_json(tmp_path / "plan.json", "voicing_plan")
    assert doc["posterior"]["n_draws"] == 8 and "of draws" in out
    for st in doc["steps"]:
        assert sum(c["win_fraction"] for c in st["posterior"]["candidates"]) == pytest.approx(1.0)


# --------------------------------------------------------------------------- vpcalib table --score

def test_table_score_ranks_positions_by_their_shape_cost(tmp_path, capsys):
    out = tmp_path / "t.json"
    code, text, err = _run(["table", "--select", "A,A@1,Am,Am@1,G7,G7@1,B7,B7@1,F", "--out", str(out),
                            "--score", "--quiet"], capsys)
    assert code == 0, err
    table = read_json(out, "pose_table")
    by_name = {}
    for e in table["positions"]:
        assert e["status"] == "ok"
        s = e["score"]
        assert s["shape_cost"] == pytest.approx(shape_cost(e, DEFAULT_WEIGHTS), rel=1e-12)
        assert sum(s["weighted"].values()) == pytest.approx(s["shape_cost"], rel=1e-12)
        by_name.setdefault(e["name"], []).append(e)
    for ents in by_name.values():
        ranked = sorted(ents, key=lambda e: e["score"]["rank_in_chord"])
        assert [e["score"]["rank_in_chord"] for e in ranked] == list(range(1, len(ents) + 1))
        costs = [e["score"]["shape_cost"] for e in ranked]
        assert costs == sorted(costs) and all(e["score"]["n_in_chord"] == len(ents) for e in ents)
    # G7@1 (E-shape barre at 3) is easier than the open G7 for the paper player; printed so
    assert by_name["G7"][0]["id"] == "G7" and by_name["G7"][0]["score"]["rank_in_chord"] == 2
    assert "G7       easiest: G7@1" in text and "hardest: G7 " in text
    assert table["score_config"]["weights"]["energy_f"] == 1.0


def test_table_without_score_has_no_scores(tmp_path, capsys):
    out = tmp_path / "t.json"
    code, text, err = _run(["table", "--select", "A,A@1", "--out", str(out), "--quiet"], capsys)
    assert code == 0, err
    table = read_json(out, "pose_table")
    assert "score_config" not in table and all("score" not in e for e in table["positions"])
    assert "easiest" not in text
    code, _, err = _run(["table", "--select", "A", "--out", str(out), "--score-config", "x.json"], capsys)
    assert code == 2 and "--score" in err


def test_table_score_little_finger_position_ranks_harder_for_a_weak_little_finger(tmp_path, capsys):
    # one chord name "Q" with three voicings: the open A (no little finger), the
    # Am barre at 5 (little finger on the D string) and the B7 barre at 2 (little finger)
    lib = {"chords": {"Q": [{"key": "Q", "suffix": "major", "positions": [
        {"frets": [-1, 0, 2, 2, 2, 0], "fingers": [0, 0, 1, 2, 3, 0], "baseFret": 1, "barres": []},
        {"frets": [1, 3, 3, 1, 1, 1], "fingers": [1, 3, 4, 1, 1, 1], "baseFret": 5, "barres": [1], "capo": True},
        {"frets": [-1, 1, 3, 1, 3, 1], "fingers": [0, 1, 3, 1, 4, 1], "baseFret": 2, "barres": [1],
         "capo": True}]}]}}
    (tmp_path / "lib.json").write_text(json.dumps(lib))
    (tmp_path / "weak.json").write_text(json.dumps(weak_little_finger().to_json()))
    rank = {}
    for who, params in (("normal", "paper"), ("weak", str(tmp_path / "weak.json"))):
        out = tmp_path / f"{who}_table.json"      # (not weak.json: that is the input, now refused)
        code, _, err = _run(["table", "--chords", str(tmp_path / "lib.json"), "--params", params,
                             "--out", str(out), "--score", "--quiet"], capsys)
        assert code == 0, err
        rank[who] = {e["id"]: e["score"] for e in read_json(out, "pose_table")["positions"]}
    # Q@1, the Am-shape barre: easier than the open shape for the paper player, harder for the weak one
    assert rank["normal"]["Q@1"]["rank_in_chord"] < rank["normal"]["Q"]["rank_in_chord"]
    assert rank["weak"]["Q@1"]["rank_in_chord"] > rank["weak"]["Q"]["rank_in_chord"]
    # the open shape barely changes; the little-finger shapes' E_f rises
    assert abs(rank["weak"]["Q"]["shape_cost"] - rank["normal"]["Q"]["shape_cost"]) < 1.0
    for q in ("Q@1", "Q@2"):
        assert rank["weak"][q]["weighted"]["energy_f"] - rank["normal"][q]["weighted"]["energy_f"] > 10.0


# --------------------------------------------------------------------------- report --plan

def test_report_draws_the_plan_with_every_candidates_cost(tmp_path, capsys, little_plans):
    from matplotlib.colors import to_rgba

    from vpcalib.report import build as R

    plan, table, out = tmp_path / "plan.json", tmp_path / "t.json", tmp_path / "rep"
    code, _, err = _run(["voicing", "--progression", LITTLE, "--out", str(plan), "--table-out", str(table),
                         "--quiet"], capsys)
    assert code == 0, err
    doc = read_json(plan, "voicing_plan")
    fig, title, caption = R.voicing_plan_figure(doc)
    top, bottom = fig.axes[:len(doc["steps"])], fig.axes[len(doc["steps"]):]
    for st, ax, bx in zip(doc["steps"], top, bottom):
        assert st["position"] in ax.get_title()
        ok = [c for c in next(c for c in doc["chords"] if c["chord"] == st["chord"])["candidates"]
              if c["status"] == "ok"]
        bars = bx.patches
        assert len(bars) == len(ok) >= 1
        chosen = [b for b, c in zip(bars, ok) if c["id"] == st["position"]]
        assert len(chosen) == 1 and chosen[0].get_facecolor() == to_rgba("C0")
        assert chosen[0].get_height() == pytest.approx(st["shape_cost"])
        # one dot per fretted string
        assert sum(len(c.get_offsets()) for c in ax.collections) == sum(f > 0 for f in st["frets"])
    assert f"{doc['total_cost']:.1f}" in caption
    code, _, err = _run(["report", "--table", str(table), "--plan", str(plan), "--progression", "A:0.5 G7:0.5",
                         "--out", str(out)], capsys)
    assert code == 0, err
    html = (out / "report.html").read_text()
    assert "<h2>Voicing plan" in html and title in html
