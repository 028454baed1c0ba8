"""The Hermite animator (paper eqs. 4-6), progressions and frame generation."""
import json

import numpy as np
import pytest

from vpcalib.core._jax import jax, jnp
from vpcalib.core.energy import energy_f
from vpcalib.core.errors import InputError
from vpcalib.motion.animate import (
    HERMITE_M,
    MotionParams,
    animate_progression,
    cubic_range,
    end_velocities,
    evaluate,
    evaluate_derivative,
    frame_times,
    frames_to_json,
    generate_frames,
    hermite,
    hermite_coefficients,
    load_progression,
    paper_motion,
    parse_progression,
    plan_progression,
    poses_at,
    poses_from_table,
    straight_line,
    transition,
)

CHORDS = ["C", "G", "Am", "F", "D", "Em"]
#: Chord changes of the E_f-dip test (open chords and the F barre, both ways).
CHANGES = [("C", "G"), ("G", "Am"), ("Am", "F"), ("F", "C"), ("D", "Em"), ("Em", "D"), ("G", "C")]
U = np.linspace(0.0, 1.0, 2001)
#: One compiled transition for every test (jit keeps compilation out of loops).
transition_jit = jax.jit(transition, static_argnums=(6,))


@pytest.fixture(scope="module")
def table():
    from vpcalib.core.chords import load_library, select
    from vpcalib.core.params import paper
    from vpcalib.core.table import build_table

    return build_table(select(load_library("builtin"), CHORDS), paper())


@pytest.fixture(scope="module")
def poses(table):
    return poses_from_table(table, CHORDS)


@pytest.fixture(scope="module")
def ef_batch():
    return jax.jit(jax.vmap(energy_f, in_axes=(0, None)))


def _pose(poses, name):
    k = CHORDS.index(name)
    return poses.a[k], poses.palm[k]


# ----------------------------------------------------------------------------- spline

def test_spline_meets_its_ends():
    rng = np.random.default_rng(0)
    a0, a1 = rng.uniform(size=(2, 5, 4))
    v0, v1 = rng.normal(size=(2, 5, 4))
    coef = hermite_coefficients(a0, a1, v0, v1)
    np.testing.assert_allclose(hermite(0.0, a0, a1, v0, v1), a0, atol=1e-9, rtol=0)
    np.testing.assert_allclose(hermite(1.0, a0, a1, v0, v1), a1, atol=1e-9, rtol=0)
    np.testing.assert_allclose(evaluate_derivative(coef, 0.0), v0, atol=1e-9, rtol=0)
    np.testing.assert_allclose(evaluate_derivative(coef, 1.0), v1, atol=1e-9, rtol=0)
    # The analytic derivative is the derivative (central differences, float64).
    for t in (0.0, 0.3, 1.0):
        h = 1e-6
        fd = (evaluate(coef, t + h) - evaluate(coef, t - h)) / (2 * h)
        np.testing.assert_allclose(evaluate_derivative(coef, t), fd, atol=1e-7)


def test_seed_matrix_typo_would_break_the_start_velocity():
    # The seed prints row 3 as [0, 0, 1, 1]; that basis gives A'(0) = V0 + V1,
    # which is why vpcalib uses the corrected one (DESIGN §3).
    seed = HERMITE_M.copy()
    seed[2] = [0, 0, 1, 1]
    g = np.array([0.2, 0.7, 1.5, -0.8])            # A0, A1, V0, V1 (one DOF)
    dbasis0 = np.array([0.0, 0.0, 1.0, 0.0])       # d/dt [t³ t² t 1] at t = 0
    assert dbasis0 @ seed @ g == pytest.approx(g[2] + g[3])
    assert dbasis0 @ HERMITE_M @ g == pytest.approx(g[2])


def test_end_velocities_use_the_core_gradient(poses):
    a0, _ = _pose(poses, "C")
    a1, _ = _pose(poses, "G")
    m = MotionParams(phi0=0.02, phi1=0.05, psi0=3.0, psi1=0.5)
    v0, v1 = jax.jit(end_velocities)(jnp.asarray(a0), jnp.asarray(a1), poses.params, m)
    # Central-difference gradient of the core's E_f, all 20 DOFs in one batch.
    def fd_grad(a):
        steps = 1e-6 * np.eye(20).reshape(20, 5, 4)
        ef = jax.jit(jax.vmap(energy_f, in_axes=(0, None)))
        return np.asarray(ef(jnp.asarray(a + steps), poses.params) - ef(jnp.asarray(a - steps), poses.params)
                          ).reshape(5, 4) / 2e-6
    np.testing.assert_allclose(v0, -0.02 * fd_grad(a0) + 3.0 * (a1 - a0), atol=1e-6)
    np.testing.assert_allclose(v1, 0.05 * fd_grad(a1) + 0.5 * (a1 - a0), atol=1e-6)


def test_transition_meets_table_shapes_and_velocities(poses):
    for c0, c1 in CHANGES[:3]:
        (a0, p0), (a1, p1) = _pose(poses, c0), _pose(poses, c1)
        tr = transition_jit(a0, a1, p0, p1, poses.params, paper_motion(), True)
        np.testing.assert_allclose(evaluate(tr.coef_a, 0.0), a0, atol=1e-9, rtol=0)
        np.testing.assert_allclose(evaluate(tr.coef_a, 1.0), a1, atol=1e-9, rtol=0)
        np.testing.assert_allclose(evaluate_derivative(tr.coef_a, 0.0), tr.v0, atol=1e-9, rtol=0)
        np.testing.assert_allclose(evaluate_derivative(tr.coef_a, 1.0), tr.v1, atol=1e-9, rtol=0)
        np.testing.assert_allclose(evaluate(tr.coef_palm, 0.0), p0, atol=1e-9, rtol=0)
        np.testing.assert_allclose(evaluate(tr.coef_palm, 1.0), p1, atol=1e-9, rtol=0)


# ------------------------------------------------------------------- the paper's claim

def _line_min(a0, a1, params):
    """Exact min over s in [0, 1] of E_f((1-s) a0 + s a1): E_f is quadratic in a,
    so along the segment it is a parabola, fixed by three values."""
    e = [float(energy_f(jnp.asarray(straight_line(s, a0, a1)), params)) for s in (0.0, 0.5, 1.0)]
    c2 = 2 * e[0] - 4 * e[1] + 2 * e[2]
    c1 = -3 * e[0] + 4 * e[1] - e[2]
    cands = [0.0, 1.0] + ([-c1 / (2 * c2)] if c2 > 0 and 0 < -c1 / (2 * c2) < 1 else [])
    return min(e[0] + c1 * s + c2 * s * s for s in cands)


def _spline_min(a0, a1, p0, p1, params, motion, ef_batch):
    tr = transition_jit(a0, a1, p0, p1, params, motion, True)
    return float(np.min(ef_batch(evaluate(tr.coef_a, U), params)))


def test_hand_relaxes_on_the_way_with_the_paper_preset(poses, ef_batch):
    """Compared: min over t of E_f(A(t)) along the animator's path (paper
    preset, bounded velocities, 2001 values of t) against the exact min over
    the straight segment (1-t) A0 + t A1 between the same two table shapes.
    The paper's claim: the hand passes through shapes of lower E_f than any on
    the segment (it relaxes and opens); we ask for at least 10 % lower."""
    for c0, c1 in CHANGES:
        (a0, p0), (a1, p1) = _pose(poses, c0), _pose(poses, c1)
        line = _line_min(a0, a1, poses.params)
        spline = _spline_min(a0, a1, p0, p1, poses.params, paper_motion(), ef_batch)
        assert spline < 0.9 * line, f"{c0}->{c1}: spline min E_f {spline:.3f} vs segment min {line:.3f}"


def test_no_dip_without_the_gradient_term(poses, ef_batch):
    """With phi0 = phi1 = 0 the path is A0 + s(t)(A1 - A0), s monotone in
    [0, 1]: the segment itself, so its min E_f equals the segment's (up to the
    t-grid) and is never lower."""
    m = MotionParams(phi0=0.0, phi1=0.0, psi0=3.0, psi1=0.0)
    for c0, c1 in CHANGES:
        (a0, p0), (a1, p1) = _pose(poses, c0), _pose(poses, c1)
        line = _line_min(a0, a1, poses.params)
        spline = _spline_min(a0, a1, p0, p1, poses.params, m, ef_batch)
        assert spline >= line - 1e-9
        assert spline - line < 1e-4 * max(1.0, line), f"{c0}->{c1}: {spline} vs {line}"


# ----------------------------------------------------------------------- in the box

def test_paths_stay_in_the_unit_box_where_v0_points_out(poses):
    """Velocity limiting keeps every path in [0, 1]. With phi0 = 0.1 or
    psi0 = 5 the raw eqs. 5-6 leave the box on many of these changes (V0
    points out on many components), so the limiter is what does it."""
    n_out_raw = n_v0_out = 0
    for motion in (paper_motion(), MotionParams(phi0=0.1, psi0=3.0), MotionParams(phi0=0.02, psi0=5.0)):
        for c0 in CHORDS:
            for c1 in CHORDS:
                if c0 == c1:
                    continue
                (a0, p0), (a1, p1) = _pose(poses, c0), _pose(poses, c1)
                raw = transition_jit(a0, a1, p0, p1, poses.params, motion, False)
                b1 = a0 + np.asarray(raw.v0) / 3.0
                n_v0_out += int(np.sum((b1 < 0) | (b1 > 1)))
                path_raw = np.asarray(evaluate(raw.coef_a, U))
                n_out_raw += int(path_raw.min() < 0 or path_raw.max() > 1)
                path = np.asarray(evaluate(transition_jit(a0, a1, p0, p1, poses.params, motion, True).coef_a, U))
                assert path.min() >= -1e-12 and path.max() <= 1 + 1e-12, f"{c0}->{c1} {motion}"
    assert n_v0_out > 0 and n_out_raw > 0


def test_limiter_keeps_the_paper_velocities_where_the_path_stays_inside(poses):
    """Components whose raw cubic stays in [0, 1] keep eqs. 5-6 exactly; with
    the paper preset on these chords that is every component of every change."""
    n_kept = 0
    for motion in (paper_motion(), MotionParams(phi0=0.1, psi0=3.0)):
        for c0, c1 in CHANGES:
            (a0, p0), (a1, p1) = _pose(poses, c0), _pose(poses, c1)
            raw = transition_jit(a0, a1, p0, p1, poses.params, motion, False)
            lim = transition_jit(a0, a1, p0, p1, poses.params, motion, True)
            path = np.asarray(evaluate(raw.coef_a, U))
            inside = (path.min(0) >= 0) & (path.max(0) <= 1)           # on a fine t-grid
            np.testing.assert_array_equal(np.asarray(lim.v0)[inside], np.asarray(raw.v0)[inside])
            n_kept += int(inside.sum())
            if motion == paper_motion():
                assert inside.all()
    assert n_kept > 0


def test_cubic_range_is_exact():
    rng = np.random.default_rng(3)
    p0, p1 = rng.uniform(size=(2, 200))
    v0, v1 = rng.normal(scale=3.0, size=(2, 200))
    lo, hi = cubic_range(p0, p1, v0, v1)
    path = np.asarray(hermite(np.linspace(0, 1, 5001), p0, p1, v0, v1))
    # The grid can only miss an extreme by ~ |A''| dt^2 / 8 < 1e-6.
    np.testing.assert_allclose(lo, path.min(0), atol=1e-6)
    np.testing.assert_allclose(hi, path.max(0), atol=1e-6)
    assert np.all(lo <= path.min(0) + 1e-12) and np.all(hi >= path.max(0) - 1e-12)


# ---------------------------------------------------------------------- progressions

def test_parse_text_progression():
    p = parse_progression("C:1 G:1 Am:1 F:2")
    assert p.chords == ("C", "G", "Am", "F")
    assert p.duration_s == 5.0
    assert [i.change_s for i in p.items] == [0.25, 0.25, 0.25, 0.25]
    q = parse_progression("C:1:0.4, F@1:0.3")
    assert q.items[0].change_s == 0.4 and q.items[0].hold_s == pytest.approx(0.6)
    assert q.items[1].chord == "F@1" and q.items[1].change_s == pytest.approx(0.15)


@pytest.mark.parametrize("text, needle", [("C:1 G", "'G'"), ("C:x", "not a number"), ("C:0", "> 0"),
                                          ("C:1:2", "change time"), ("", "empty")])
def test_bad_text_progression_is_a_clear_error(text, needle):
    with pytest.raises(InputError, match=needle):
        parse_progression(text)


def test_json_progression(tmp_path):
    doc = {"format": "vpcalib.progression", "version": 1, "default_change_s": 0.2,
           "chords": [{"chord": "C", "duration_s": 1.0}, {"chord": "G", "duration_s": 0.5, "change_s": 0.1}]}
    f = tmp_path / "prog.json"
    f.write_text(json.dumps(doc))
    p = load_progression(str(f))
    assert p.chords == ("C", "G") and p.items[0].change_s == 0.2 and p.items[1].change_s == 0.1
    doc["chords"][0]["duration_s"] = -1
    f.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"prog.json.*\$\.chords\[0\]"):
        load_progression(str(f))


def test_missing_chord_names_it(table):
    with pytest.raises(InputError, match="'Bb7'"):
        poses_from_table(table, ["C", "Bb7"])


# ------------------------------------------------------------------------------ frames

def test_frames_count_range_and_ends(table, poses):
    prog = parse_progression("C:1 G:1 Am:1 F:2")
    frames, p, plan = animate_progression(table, prog, 30)
    assert frames.a.shape == (150, 5, 4) and frames.landmarks_mm.shape == (150, 21, 3)
    a = np.asarray(frames.a)
    assert a.min() >= 0.0 and a.max() <= 1.0
    by_id = {e["id"]: e for e in table["positions"]}
    # Each chord is met exactly at its onset (frames 0, 30, 60, 90), with the
    # table's shape, landmarks and E_f.
    for k, name in zip((0, 30, 60, 90), prog.chords):
        e = by_id[name]
        np.testing.assert_allclose(a[k], e["a"], atol=1e-9)
        np.testing.assert_allclose(frames.landmarks_mm[k], e["landmarks_mm"], atol=1e-4)
        assert float(frames.energy_f[k]) == pytest.approx(e["energy_f"], abs=1e-5)
        assert prog.chords[int(frames.chord[k])] == name and not bool(frames.changing[k])
    # During a change the frame is labelled with its target chord.
    k = 27  # t = 0.9 s, inside the C -> G change (0.75 .. 1.0 s)
    assert bool(frames.changing[k]) and prog.chords[int(frames.chord[k])] == "G"
    assert len(frame_times(2.5, 24)) == 60


def test_batched_frames_match_single_transitions(table, poses):
    prog = parse_progression("C:1 G:0.5:0.5")
    p = poses_from_table(table, prog.chords)
    plan = plan_progression(prog, p)
    t = jnp.asarray([0.1, 0.75, 0.8, 0.95, 1.2, 1.49])
    a, palm, *_ = poses_at(plan, t)
    tr = transition_jit(p.a[0], p.a[1], p.palm[0], p.palm[1], p.params, paper_motion(), True)
    for k, tk in enumerate(np.asarray(t)):
        u = np.clip((tk - 0.75) / 0.25, 0, 1) if tk < 1.0 else 0.0
        want_a = evaluate(tr.coef_a, u) if tk < 1.0 else p.a[1]
        want_p = evaluate(tr.coef_palm, u) if tk < 1.0 else p.palm[1]
        np.testing.assert_allclose(a[k], want_a, atol=1e-12)
        np.testing.assert_allclose(palm[k], want_p, atol=1e-9)


def test_frames_json_validates(table, tmp_path):
    from vpcalib.core.io import read_json, write_json

    prog = parse_progression("C:0.5 Em:0.5")
    frames, _, _ = animate_progression(table, prog, 10)
    doc = frames_to_json(frames, prog, 10, paper_motion(), "t.json")
    out = write_json(tmp_path / "frames.json", doc, "frames")
    back = read_json(out, "frames")
    assert back["n_frames"] == 10 and len(back["frames"]) == 10
    f = back["frames"][7]
    assert set(f) >= {"t", "chord", "a", "palm", "landmarks_mm", "energy_f"}
    assert f["t"] == pytest.approx(0.7) and f["chord"] == "Em"
    doc["frames"][0]["a"][0][0] = 1.5
    with pytest.raises(InputError, match="frames"):
        write_json(tmp_path / "bad.json", doc, "frames")


def test_generate_frames_is_one_batch(table, poses):
    # A whole song in one call: 10 minutes at 60 fps.
    prog = parse_progression(" ".join(["C:2 G:2 Am:2 F:2"] * 75))
    p = poses_from_table(table, prog.chords)
    frames = generate_frames(plan_progression(prog, p), 60)
    assert frames.a.shape[0] == 600 * 60
    assert float(jnp.min(frames.a)) >= 0 and float(jnp.max(frames.a)) <= 1


def test_sorted_fast_path_matches_vmapped_frames(table):
    prog = parse_progression("C:0.7 G:0.4:0.4 Am:1 F:0.5")
    p = poses_from_table(table, prog.chords)
    plan = plan_progression(prog, p)
    t = jnp.asarray(np.sort(np.random.default_rng(1).uniform(0, prog.duration_s, 500)))
    fast = poses_at(plan, t, sorted_times=True)
    ref = poses_at(plan, t, sorted_times=False)
    for x, y in zip(fast, ref):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-12, rtol=0)


def test_a_chord_shorter_than_a_frame_is_refused(capsys, tmp_path):
    """'C:0.01 G:0.01' at 10 fps gave one frame of C and never reached G, with exit 0."""
    from vpcalib.cli.main import main

    assert main(["table", "--chords", "builtin", "--select", "C,G", "--params", "paper",
                 "--out", str(tmp_path / "t.json"), "--quiet"]) == 0
    capsys.readouterr()
    rc = main(["animate", "--table", str(tmp_path / "t.json"), "--progression", "C:1 G:0.01", "--fps", "10",
               "--frames-out", str(tmp_path / "f.json"), "--no-video"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "'G' lasts 0.01 s" in err[0] and not (tmp_path / "f.json").exists()
