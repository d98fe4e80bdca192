"""Finds the uav75 photos that truly overlap, with the homography between them: the truth of a
real-photo survey, uav75 train + val as one survey (`trestle-lab bench --pairs`).

Some uav75 photos show the same surface (crops of one frame, or neighbouring frames, at scale
changes up to 2.5x), and the repetitive planking joints give confident but false SIFT
homographies between unrelated photos. A pair is kept when two independent checks agree, and a
third says whether its labels do:

1. Geometry: SIFT (the 3000 strongest, and as many again on each photo enlarged 2x so that a
   2.5x zoom still finds enough small features), mutual nearest neighbours (FLANN, 4 trees, 64
   checks) passing Lowe's ratio 0.8, then a MAGSAC homography with at least MIN_INLIERS
   inliers; its scale within 1/4..4 and its perspective mild.
2. Pixels: the zero-mean normalised cross-correlation of one photo warped onto the other, over
   their overlap, at least MIN_ZNCC (unrelated planking scores near 0.1-0.3, true overlaps
   above 0.8).
3. Labels (`labels_agree`, not a condition): where the overlap holds labelled crack in either
   photo, at least MIN_AGREE of each photo's crack pixels lie within TOL px (in the other
   photo's pixels) of the other's. Where they disagree, one annotator left a crack out; the
   bench links only cracks that agree, so such a pair may be an overlap without defect pairs.

    python3 models/training/uav75_pairs.py search --data ../shared/data \
        --out docs/bench/uav75-pairs.json
    cargo run --release --bin trestle-lab -- bench --pairs docs/bench/uav75-pairs.json --detection model \
        --variants retrieval --out docs/bench/uav75-pairs-model.md

`search` writes every candidate with its checks (kept or not, and why), so the list can be read
and argued with; the photos are listed by path relative to --data, and never copied.
`trestle-lab bench --pairs` (crates/trestle-lab/src/bench/pairs.rs) turns the list into its survey: truth cracks are
the labels' cracks, one defect where two agree under a kept pair's homography. Needs
python3-opencv (Debian) and numpy.
"""

from __future__ import annotations

import argparse
import glob
import itertools
import json
import os

import cv2
import numpy as np

MIN_INLIERS = 12
MIN_ZNCC = 0.6
MIN_AGREE = 0.5
TOL = 4.0
MIN_CRACK_OVERLAP = 30
MIN_OVERLAP = 0.05


def photos(data: str):
    out = []
    for split in ("train", "val"):
        for f in sorted(glob.glob(os.path.join(data, "uav75", f"{split}_img", "*.jpg"))):
            stem = os.path.splitext(os.path.basename(f))[0]
            lab = os.path.join(data, "uav75", f"{split}_lab", stem + ".png")
            out.append((f"{split}/{stem}", f, lab))
    return out


def load(f: str, lab: str):
    gray = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
    red = cv2.imread(lab, cv2.IMREAD_UNCHANGED)
    red = red[..., 2] if red.ndim == 3 else red  # OpenCV is BGR(A): red is channel 2
    return gray, (red == 255).astype(np.uint8)


def features(sift, gray):
    kp, des = sift.detectAndCompute(gray, None)
    big = cv2.resize(gray, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC)
    kp2, des2 = sift.detectAndCompute(big, None)
    pts = [k.pt for k in kp] + [(k.pt[0] / 2, k.pt[1] / 2) for k in kp2]
    descs = [d for d in (des, des2) if d is not None]
    if not descs:
        return np.zeros((0, 2), np.float32), None
    return np.float32(pts), np.vstack(descs)


def mutual_ratio(da, db):
    m = cv2.FlannBasedMatcher(dict(algorithm=1, trees=4), dict(checks=64))
    ab = m.knnMatch(da, db, k=2)
    ba = m.knnMatch(db, da, k=2)
    back = {x[0].queryIdx: x[0].trainIdx for x in ba if len(x) == 2 and x[0].distance < 0.8 * x[1].distance}
    return [(x[0].queryIdx, x[0].trainIdx) for x in ab
            if len(x) == 2 and x[0].distance < 0.8 * x[1].distance and back.get(x[0].trainIdx) == x[0].queryIdx]


def scale_of(h):
    return float(np.sqrt(abs(np.linalg.det(h[:2, :2]))))


def overlap_fraction(h, shape_a, shape_b):
    """Share of the smaller footprint common to both (a warped into b's frame)."""
    ha, wa = shape_a
    hb, wb = shape_b
    corners = cv2.perspectiveTransform(np.float32([[[0, 0], [wa, 0], [wa, ha], [0, ha]]]), h)[0]
    if not np.all(np.isfinite(corners)):
        return 0.0
    box = np.float32([[0, 0], [wb, 0], [wb, hb], [0, hb]])
    inter, _ = cv2.intersectConvexConvex(corners, box)
    footprint = abs(cv2.contourArea(corners))
    return float(inter / max(1.0, min(footprint, wb * hb)))


def zncc(a, b, valid):
    x, y = a[valid].astype(np.float64), b[valid].astype(np.float64)
    if x.size < 500:
        return 0.0
    x, y = x - x.mean(), y - y.mean()
    d = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / d) if d > 0 else 0.0


def agreement(src, dst, valid, tol):
    """Share of `src` crack pixels (inside `valid`) within `tol` px of a `dst` crack pixel."""
    pts = (src > 0) & valid
    n = int(pts.sum())
    if n == 0:
        return n, 1.0
    dist = cv2.distanceTransform((dst == 0).astype(np.uint8), cv2.DIST_L2, 3)
    return n, float((dist[pts] <= tol).mean())


def check(h, a, b):
    """The pixel and label checks of a (gray, crack) warped by h onto b."""
    (ga, ca), (gb, cb) = a, b
    hb, wb = gb.shape
    warped = cv2.warpPerspective(ga, h, (wb, hb), flags=cv2.INTER_LINEAR)
    inside = cv2.warpPerspective(np.ones_like(ga), h, (wb, hb), flags=cv2.INTER_NEAREST) > 0
    inside = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    # A warped 1-px line stays a line: warp a slightly thickened mask, then thin it by threshold.
    crack_a = cv2.warpPerspective(cv2.dilate(ca, np.ones((3, 3), np.uint8)) * 255, h, (wb, hb),
                                  flags=cv2.INTER_LINEAR) >= 128
    s = scale_of(h)
    tol = TOL * max(1.0, s)
    n_ab, ab = agreement(crack_a.astype(np.uint8), cb, inside, tol)
    n_ba, ba = agreement(cb, crack_a.astype(np.uint8), inside, tol)
    return {
        "zncc": round(zncc(warped, gb, inside), 3),
        "crack_px": [n_ab, n_ba],
        "crack_agree": [round(ab, 3), round(ba, 3)],
    }


def search(args):
    cv2.setRNGSeed(0)
    items = photos(args.data)
    sift = cv2.SIFT_create(nfeatures=3000, contrastThreshold=0.02)
    loaded = [load(f, lab) for _, f, lab in items]
    feats = [features(sift, g) for g, _ in loaded]
    out = []
    for i, j in itertools.combinations(range(len(items)), 2):
        (pa, da), (pb, db) = feats[i], feats[j]
        if da is None or db is None:
            continue
        m = mutual_ratio(da, db)
        if len(m) < MIN_INLIERS:
            continue
        src = np.float32([pa[q] for q, _ in m])
        dst = np.float32([pb[t] for _, t in m])
        h, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0, maxIters=5000, confidence=0.999)
        if h is None:
            continue
        inliers = int(inl.sum())
        if inliers < MIN_INLIERS:
            continue
        rec = {"a": items[i][0].replace("/", "_"), "b": items[j][0].replace("/", "_"),
               "matches": len(m), "inliers": inliers,
               "homography": [[round(float(v), 8) for v in row] for row in h],
               "scale": round(scale_of(h), 3)}
        why = []
        s = rec["scale"]
        if not 0.25 <= s <= 4.0 or abs(h[2, 0]) > 2e-3 or abs(h[2, 1]) > 2e-3:
            why.append("implausible homography")
        else:
            rec["overlap"] = round(overlap_fraction(h, loaded[i][0].shape, loaded[j][0].shape), 3)
            if rec["overlap"] < MIN_OVERLAP:
                why.append("overlap under %.2f" % MIN_OVERLAP)
            # Check in the direction that shrinks (the zoomed-in photo warped onto the other).
            if s <= 1.0:
                rec.update(check(h, loaded[i], loaded[j]))
            else:
                r = check(np.linalg.inv(h), loaded[j], loaded[i])
                r["crack_px"].reverse()
                r["crack_agree"].reverse()
                rec.update(r)
            if rec["zncc"] < MIN_ZNCC:
                why.append("zncc under %.2f" % MIN_ZNCC)
            # Labels that disagree do not make the overlap false (one photo's annotator may
            # have left a crack out): the pair is kept, and `build` links only the crack
            # components that agree.
            rec["labels_agree"] = max(rec["crack_px"]) < MIN_CRACK_OVERLAP or min(rec["crack_agree"]) >= MIN_AGREE
        rec["kept"] = not why
        if why:
            rec["why_not"] = why
        out.append(rec)
        print(json.dumps(rec), flush=True)
    kept = [r for r in out if r["kept"]]
    doc = {
        "recipe": "python3 models/training/uav75_pairs.py search --data ../shared/data --out %s" % args.out,
        "checks": {"min_inliers": MIN_INLIERS, "min_zncc": MIN_ZNCC, "min_crack_agree": MIN_AGREE,
                   "tolerance_px": TOL, "min_overlap": MIN_OVERLAP},
        "photos": [{"name": name.replace("/", "_"), "photo": os.path.relpath(f, args.data),
                    "label": os.path.relpath(lab, args.data)} for name, f, lab in items],
        "kept": len(kept),
        "candidates": out,
    }
    with open(args.out, "w") as f:
        json.dump(doc, f, indent=1)
    print(f"{len(kept)} pairs kept of {len(out)} candidates", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("search")
    s.add_argument("--data", default="../shared/data")
    s.add_argument("--out", required=True)
    search(ap.parse_args())


if __name__ == "__main__":
    main()
