"""Chooses the crack model's kept epoch and threshold on the held-out folds of
crack_data.fold, from the logs that `train_crack.py --fold K` writes, and reports mean and
spread over the folds.

    python models/training/crack_folds.py --runs ../folds/fold0 ... ../folds/fold4 \
        --out models/crack-seg.folds.json

A fold's score at an (epoch, threshold) is the mean over the three sets (uavcrack, uav75,
cfd) of crack IoU on that fold's held-out photos, so the 5-12 uav75 photos of a fold weigh as
much as its 187 uavcrack tiles. The choice is the (epoch, threshold) with the best mean score
over the folds. IoU, not F1 at 2 px: within its 2 px of tolerance F1 does not see a mask
drawn wider than the crack, so it keeps rewarding lower thresholds (fatter masks, which merge
neighbouring cracks and overstate widths); on fold 0 it picked the lowest threshold tried. Also reported, at the choice: each set's IoU, precision and recall at
2 px, per fold and pooled over the folds, and the threshold each set alone would pick.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics

SETS = ("uavcrack", "uav75", "cfd")


def scores(t: list[int]) -> dict:
    tp, fp, fn, pred, pred_hit, true, true_hit = t
    p = pred_hit / max(1, pred)
    r = true_hit / max(1, true)
    return {"iou": tp / max(1, tp + fp + fn), "precision_2px": p, "recall_2px": r,
            "f1_2px": 2 * p * r / max(1e-9, p + r)}


def add(a: list[int], b: list[int]) -> list[int]:
    return [x + y for x, y in zip(a, b)]


def load(run: str) -> dict[int, dict]:
    out = {}
    with open(os.path.join(run, "log.jsonl")) as f:
        for line in f:
            r = json.loads(line)
            out[r["epoch"]] = r
    return out


def spread(values: list[float]) -> dict:
    return {"mean": round(statistics.mean(values), 4),
            "sd": round(statistics.pstdev(values), 4),
            "min": round(min(values), 4), "max": round(max(values), 4)}


def write_held(data: str, k: int, out: str):
    """Fold k's held-out photos and labels, in the form `trestle-lab bench-detection --sweep`
    reads (models/crack-seg.validation.json): per set, its crack rule and [photo, label]
    paths relative to the data root."""
    import crack_data

    rel = lambda p: os.path.relpath(p, data)
    # The tiles the fold scores take (every other uavcrack tile).
    every = crack_data.SCORE_EVERY
    files = {n: {"crack": crack_data.CRACK_RULE[n],
                 "pairs": [[rel(s.image_path), rel(s.label_path)]
                           for s in crack_data.fold(data, n, k)[1][:: every.get(n, 1)]]}
             for n in SETS}
    with open(out, "w") as f:
        json.dump(files, f, indent=1)
        f.write("\n")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", nargs="+", help="the --work folders of the folds")
    ap.add_argument("--out", required=True)
    ap.add_argument("--held", type=int, default=None,
                    help="write fold K's held-out files to --out instead (for bench-detection --sweep)")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--last-epoch", action="store_true",
                    help="choose the threshold at the folds' last epoch only: for a model trained "
                         "to the end of a longer schedule than the folds' and kept at its last epoch")
    args = ap.parse_args()
    if args.held is not None:
        write_held(args.data, args.held, args.out)
        return
    if not args.runs:
        raise SystemExit("--runs is needed")
    runs = [load(r) for r in args.runs]
    epochs = sorted(set.intersection(*(set(r) for r in runs)))
    thresholds = runs[0][epochs[0]]["thresholds"]
    table = []
    for e in epochs:
        for i, t in enumerate(thresholds):
            per_fold = []
            for r in runs:
                held = r[e]["held"]
                per_fold.append(statistics.mean(scores(held[s][i])["iou"] for s in SETS))
            table.append({"epoch": e, "threshold": t, "score": statistics.mean(per_fold),
                          "per_fold": per_fold})
    pool = [x for x in table if x["epoch"] == epochs[-1]] if args.last_epoch else table
    best = max(pool, key=lambda x: (round(x["score"], 6), x["epoch"]))
    e, i = best["epoch"], thresholds.index(best["threshold"])
    at_choice = {}
    for s in SETS:
        folds = [scores(r[e]["held"][s][i]) for r in runs]
        pooled = [0] * 7
        for r in runs:
            pooled = add(pooled, r[e]["held"][s][i])
        alone = max(range(len(thresholds)), key=lambda j: statistics.mean(
            scores(r[e]["held"][s][j])["iou"] for r in runs))
        # The highest recall at 2 px whose pooled precision at 2 px is at least 0.85.
        at_085 = None
        for j, t in enumerate(thresholds):
            tot = [0] * 7
            for r in runs:
                tot = add(tot, r[e]["held"][s][j])
            sc = scores(tot)
            if sc["precision_2px"] >= 0.85 and (at_085 is None or sc["recall_2px"] > at_085["recall_2px"]):
                at_085 = {"threshold": t, **{k: round(v, 4) for k, v in sc.items()}}
        at_choice[s] = {
            "per_fold": [{k: round(v, 4) for k, v in f.items()} for f in folds],
            "over_folds": {k: spread([f[k] for f in folds]) for k in folds[0]},
            "pooled": {k: round(v, 4) for k, v in scores(pooled).items()},
            "images_per_fold": [r[e]["held_images"][s] for r in runs],
            "best_threshold_alone": thresholds[alone],
            "best_recall_at_precision_085": at_085,
        }
    by_epoch = []
    for ep in epochs:
        rows = [x for x in table if x["epoch"] == ep]
        top = max(rows, key=lambda x: x["score"])
        by_epoch.append({"epoch": ep, "best_threshold": top["threshold"],
                         "score": round(top["score"], 4)})
    out = {
        "recipe": "train_crack.py --fold K (K = 0..4), then crack_folds.py",
        "criterion": "mean over uavcrack, uav75 and cfd of crack IoU on the held-out fold, "
                     "averaged over the folds",
        "folds": [r[e]["fold"] for r in runs],
        "mix": runs[0][e]["mix"], "epochs": len(epochs),
        "choice": {"epoch": e, "threshold": best["threshold"],
                   "rule": "best threshold at the last epoch" if args.last_epoch
                           else "best epoch and threshold",
                   "score": spread(best["per_fold"])},
        "by_epoch": by_epoch,
        "at_choice": at_choice,
    }
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps({k: out[k] for k in ("choice", "by_epoch")}, indent=1))
    for s in SETS:
        print(s, json.dumps({k: v for k, v in at_choice[s].items() if k != "per_fold"}))


if __name__ == "__main__":
    main()
