#!/usr/bin/env python3
"""Chooses the crack class's hysteresis and joining setting over held-out folds: each fold's
`trestle-lab bench-detection --sweep` report (its fold model on its held-out photos, the list
from `crack_folds.py --held K`), combined as the crack recipe is (MODEL_CARD.md): F1 at 2 px
averaged over the folds, the counts summed. Then the sweep's own rule (`bench::joining::choose`):
among settings within 0.005 of the best mean F1 whose detections on two or more labelled cracks
are at most 1.5 % of all, the fewest detections per labelled crack (ties: fewer merged, then the
earlier, simpler setting).

    python3 scripts/lab/joining_folds.py target/sweep-fold0.json target/sweep-fold1.json \
        --out docs/bench/crack-joining-folds.json
"""
import argparse
import json
import statistics

F1_GIVEN_UP = 0.005
MERGED_SHARE = 0.015


def key(setting):
    return (setting["continue_threshold"], setting["join_gap"], setting["branch_gap"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sweeps", nargs="+")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    folds = [json.load(open(p)) for p in args.sweeps]
    rows = {}
    for fold in folds:
        for r in fold["sets"]["pooled"]:
            rows.setdefault(key(r["setting"]), []).append(r)
    table = []
    for k, rs in rows.items():
        if len(rs) != len(folds):
            continue
        counts = {c: sum(r["counts"][c] for r in rs) for c in rs[0]["counts"]}
        table.append({
            "setting": rs[0]["setting"],
            "f1_2px": statistics.mean(r["pixels"]["f1_2px"] for r in rs),
            "f1_2px_per_fold": [round(r["pixels"]["f1_2px"], 4) for r in rs],
            "per_labelled": counts["detections"] / max(1, counts["labelled"]),
            "counts": counts,
        })
    best = max(r["f1_2px"] for r in table)
    eligible = [r for r in table if r["f1_2px"] >= best - F1_GIVEN_UP
                and r["counts"]["merged"] <= MERGED_SHARE * r["counts"]["detections"]]
    chosen = min(eligible, key=lambda r: (r["per_labelled"], r["counts"]["merged"])) if eligible else None
    out = {"sweeps": args.sweeps, "models": [f["version"] for f in folds],
           "files": [f["files"] for f in folds], "best_mean_f1_2px": best,
           "chosen": chosen, "rows": table}
    json.dump(out, open(args.out, "w"), indent=1)
    plain = next(r for r in table if key(r["setting"]) == (None, None, None))
    for name, r in (("no joining", plain), ("chosen", chosen)):
        if r:
            print(name, json.dumps({k: r[k] for k in ("setting", "f1_2px", "f1_2px_per_fold", "per_labelled", "counts")}))


if __name__ == "__main__":
    main()
