"""Exploration, not used by vpcalib (superseded by vpcalib/photos/neck_detect.py with
neck_wires.py and neck_numbering.py, see docs/neck.md): neck registration WITHOUT marks,
from detected lines.

LSD segments -> the dominant (string) direction -> the fretboard band -> fret-wire lines
across it -> their positions along the neck numbered by a RANSAC 1D projective fit to
fret_x(n), the nut taken as the lowest-numbered line found. Compared with the annotated
fret marks of ../shared/data/real/guitar-photos: a photo is "good" when at least half its
annotated wires lie within a quarter fret spacing of the detected wire of that number.

Measured (Dec 2026): 26 of 60 photos get a numbering, 5 of them good. Finding the nut
(the absolute numbering: shifting all fret numbers is an affine map of x, invisible to
the fit) is the weak step. Usage::

    .venv/bin/python scripts/explore_neck_lines.py
"""
from pathlib import Path

import numpy as np


def detect(gray, max_side=640):
    import cv2

    s = min(1.0, max_side / max(gray.shape))
    g = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else gray
    seg = cv2.createLineSegmentDetector().detect(g)[0]
    if seg is None: return None, s
    return seg.reshape(-1, 4) / s, s

def fret_positions(gray):
    """Fret-wire lines: (direction of strings unit (2,), origin (2,), u positions sorted, band (w0,w1))."""
    seg, s = detect(gray)
    if seg is None or len(seg) < 10: return None
    d = seg[:, 2:] - seg[:, :2]; L = np.hypot(d[:, 0], d[:, 1]); ang = np.mod(np.arctan2(d[:, 1], d[:, 0]), np.pi)
    hist, edges = np.histogram(ang, bins=90, range=(0, np.pi), weights=L ** 2)
    hist = hist + np.roll(hist, 1) + np.roll(hist, -1)
    th = (edges[np.argmax(hist)] + np.pi / 180)
    e = np.array([np.cos(th), np.sin(th)]); nrm = np.array([-e[1], e[0]])
    dang = np.abs(((ang - th) + np.pi / 2) % np.pi - np.pi / 2)
    mid = 0.5 * (seg[:, :2] + seg[:, 2:])
    st = (dang < np.radians(4)) & (L > 0.05 * max(gray.shape))
    if st.sum() < 4: return None
    w = mid[st] @ nrm
    # the band: central 90% of string-segment length across
    order = np.argsort(w); cw = np.cumsum(L[st][order]); cw /= cw[-1]
    w0, w1 = w[order][np.searchsorted(cw, 0.05)], w[order][min(np.searchsorted(cw, 0.95), len(w) - 1)]
    band = w1 - w0
    if band < 10: return None
    fr = (dang > np.radians(55)) & (L > 0.35 * band)
    wm = mid @ nrm
    fr &= (wm > w0 - 0.2 * band) & (wm < w1 + 0.2 * band)
    if fr.sum() < 4: return None
    # u at the band centre line
    wc = 0.5 * (w0 + w1)
    p0, p1 = seg[fr, :2], seg[fr, 2:]
    a0, a1 = p0 @ nrm, p1 @ nrm
    t = (wc - a0) / np.where(np.abs(a1 - a0) > 1e-9, a1 - a0, 1e-9)
    pc = p0 + t[:, None] * (p1 - p0)
    u = np.sort(pc @ e)
    # merge within 1 % of the band... of the image
    merged = [u[0]]
    for v in u[1:]:
        if v - merged[-1] > 0.25 * band: merged.append(v)
        else: merged[-1] = 0.5 * (merged[-1] + v)
    return e, nrm, np.array(merged), (w0, w1), wc

def proj1d(X, U):
    """u = (a X + b) / (c X + 1) least squares."""
    A = np.column_stack([X, np.ones_like(X), -U * X]); sol, *_ = np.linalg.lstsq(A, U, rcond=None)
    return sol
def pred(sol, X):
    a, b, c = sol; return (a * X + b) / (c * X + 1)

def number_frets(u, neck, tol=0.2):
    """Relative numbering + nut: returns {wire n: u} or None."""
    best = None
    n = len(u)
    if n < 4: return None
    for flip in (False, True):
        uu = -u[::-1] if flip else u   # spacing decreases with increasing index after orientation
        for i in range(n - 2):
            for g1 in (1, 2):
                for g2 in (1, 2):
                    for j in range(i + 1, min(i + 3, n - 1)):
                        for k in range(j + 1, min(j + 3, n)):
                            m = np.array([0, g1, g1 + g2]); X = neck.fret_x(m + 1.0)
                            sol = proj1d(X, uu[[i, j, k]])
                            ms = np.arange(-3, 22); P = pred(sol, neck.fret_x(ms + 1.0))
                            if not np.all(np.diff(P) > 0): continue
                            sp = np.gradient(P)
                            dist = np.abs(uu[:, None] - P[None, :])
                            jm = np.argmin(dist, 1); ok = dist[np.arange(n), jm] < tol * sp[jm]
                            score = ok.sum()
                            if best is None or score > best[0]:
                                best = (score, flip, sol, jm, ok)
    if best is None or best[0] < 4: return None
    score, flip, sol, jm, ok = best
    uu = -u[::-1] if flip else u
    ms = np.arange(-3, 22)
    rel = ms[jm[ok]]
    sol = proj1d(neck.fret_x(rel + 1.0), uu[ok])
    # the nut: lowest relative index with a line, below which (inside the data range) none
    r = rel.min()
    out = {int(mm - r): (-v if flip else v) for mm, v in zip(rel, uu[ok])}
    return out, score, flip

def register(gray, neck):
    fp = fret_positions(gray)
    if fp is None: return None
    e, nrm, u, band, wc = fp
    nb = number_frets(u, neck)
    if nb is None: return None
    wires, score, flip = nb
    return e, nrm, wires, band, wc


def main():
    import cv2

    from vpcalib.core.neck import NeckGeometry
    from vpcalib.photos.neck_csv import read_csv_folder

    folder = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "real" / "guitar-photos"
    neck = NeckGeometry()

    doc=read_csv_folder(folder)
    nreg=ngood=0
    for ph in doc['photos']:
        g=cv2.imread(str(folder / ph['image']), 0)
        r=register(g,neck)
        if r is None: print(ph['image'],'refused'); continue
        e,nrm,wires,band,wc=r
        nreg+=1
        marks=[(p['fret'],np.array(p['xy_px'])) for p in ph['points'] if p['kind']=='fret_edge']
        # compare: annotated wire n mark projected on e vs detected wire n u
        errs=[]
        for n,m in marks:
            if n in wires and n-1 in wires:
                sp=abs(wires[n]-wires[n-1]); errs.append(abs(m@e-wires[n])/sp)
            elif n in wires and n+1 in wires:
                sp=abs(wires[n+1]-wires[n]); errs.append(abs(m@e-wires[n])/sp)
            else: errs.append(9)
        good=np.mean(np.array(errs)<0.25)>=0.5 if errs else False
        ngood+=good
        print(ph['image'],'wires',sorted(wires)[:8],'good' if good else 'BAD', np.round(errs[:5],2))
    print('registered',nreg,'good',ngood)


if __name__ == "__main__":
    main()
