"""How much crack IoU the test labels leave room for (the model card's "label ceiling" table).

    python models/training/label_ceiling.py --data ../shared/data \
        --model models/crack-seg-effnetlite1.onnx --threshold 0.65 --overlays target/label-ceiling

Two measurements per test set, with the scores of crack_eval.Tally (those of the model card
and of `trestle-lab bench-detection`):

- The labels against themselves moved by one pixel: shifted one pixel (the mean over the four
  directions) and grown by one pixel on every side. Such a drawing finds every labelled crack
  and follows it to within a pixel: its F1 at 2 px is 1. Its IoU shows how exactly a
  model must retrace the annotator's pixels to reach a target.
- Without --labels-only: where the model and the labels disagree by more than the 2 px
  tolerance. "Unlabelled" is the share of predicted crack pixels more than 2 px from any
  labelled one, "missed" the share of labelled crack pixels more than 2 px from any predicted
  one (1 - precision and 1 - recall at 2 px). With --overlays, the images with the most of
  each are written side by side (photo | label in green | prediction, red off the label,
  yellow on it) to be read by eye: an "unlabelled" pixel may be a crack the label leaves out.

The prediction runs through the service's tiling (crack_eval.tiled_probability).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

import crack_data
import fit
from crack_eval import Tally, add_study_args, dilate, study_samples, tiled_probability

SHIFTS = ((0, 1), (1, 0), (0, -1), (-1, 0))


def moved_by_one(samples) -> dict:
    """IoU of the labels against themselves shifted, and grown, by one pixel."""
    shifted, grown = Tally(), Tally()
    for s in samples:
        truth = torch.from_numpy(s.label == crack_data.CRACK)
        for d in SHIFTS:
            shifted.add(torch.roll(truth, d, (0, 1)), truth)
        grown.add(dilate(truth, 1), truth)
    a, b = shifted.scores(), grown.scores()
    return {"shifted_iou": a["iou"], "grown_iou": b["iou"]}


def disagreement(run, samples, threshold: float):
    """Scores of the model (its "unlabelled" share is 1 - precision at 2 px, its "missed" share
    1 - recall at 2 px), and per image (unlabelled, missed, prediction) for the overlays."""
    tally, per_image = Tally(), []
    for s in samples:
        pred = torch.from_numpy(tiled_probability(run, s.image) >= threshold)
        before = tally.beyond_tolerance()
        tally.add(pred, torch.from_numpy(s.label == crack_data.CRACK))
        unlabelled, missed = (n - m for n, m in zip(tally.beyond_tolerance(), before))
        per_image.append((unlabelled, missed, pred.numpy()))
    scores = tally.scores()
    scores["unlabelled"] = 1 - scores["precision_2px"]
    scores["missed"] = 1 - scores["recall_2px"]
    return scores, per_image


def overlay(sample, pred: np.ndarray) -> np.ndarray:
    truth = sample.label == crack_data.CRACK
    label, drawn = sample.image.copy(), sample.image.copy()
    label[truth] = (0, 255, 0)
    drawn[pred] = (255, 0, 0)
    drawn[pred & truth] = (255, 255, 0)
    return np.concatenate([sample.image, label, drawn], 1)


def write_overlays(out: str, name: str, samples, per_image, count: int):
    from PIL import Image

    os.makedirs(out, exist_ok=True)
    for key, which in ((0, "unlabelled"), (1, "missed")):
        order = sorted(range(len(samples)), key=lambda i: -per_image[i][key])[:count]
        rows = [overlay(samples[i], per_image[i][2]) for i in order]
        width = max(r.shape[1] for r in rows)
        rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
        Image.fromarray(np.concatenate(rows, 0)).save(os.path.join(out, f"{name}-{which}.png"))


def main():
    ap = argparse.ArgumentParser()
    add_study_args(ap)
    ap.add_argument("--labels-only", action="store_true", help="only the labels moved by one pixel")
    ap.add_argument("--overlays", help="a folder for the overlays of the worst images")
    ap.add_argument("--count", type=int, default=4, help="images per overlay")
    args = ap.parse_args()
    run = None if args.labels_only else fit.onnx_runner(args.model, args.threads)
    head = "| test set | images | IoU shifted 1 px | IoU grown 1 px |"
    rule = "|---|---|---|---|"
    if run:
        head += " model IoU | model F1 @ 2 px | unlabelled | missed |"
        rule += "---|---|---|---|"
    print(head)
    print(rule)
    for name in ("uavcrack", "uav75", "cfd"):
        samples = study_samples(args, name)
        if not samples:
            print(f"| {name} | 0 | (no data) | |")
            continue
        m = moved_by_one(samples)
        row = f"| {name} | {len(samples)} | {m['shifted_iou']:.3f} | {m['grown_iou']:.3f} |"
        if run:
            scores, per_image = disagreement(run, samples, args.threshold)
            row += (f" {scores['iou']:.3f} | {scores['f1_2px']:.3f} | {scores['unlabelled']:.3f} |"
                    f" {scores['missed']:.3f} |")
            if args.overlays:
                write_overlays(args.overlays, name, samples, per_image, args.count)
        print(row, flush=True)


if __name__ == "__main__":
    main()
