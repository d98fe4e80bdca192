"""Exports the ruler model to ONNX, checks it against PyTorch, picks its threshold on validation
renders, renders the fixed test set (written to --test-out for `trestle-lab bench-detection`) and
scores it through ONNX Runtime with the service's tiling: ruler pixel IoU and instance AP50.

    python models/training/export_ruler.py --checkpoint /tmp/ruler-train/best.pt \
        --data ../shared/data --out models/ruler-seg-effnetlite0.onnx --test-out target/ruler-test

The test renders lie on the test surfaces (uav75 val, cfd test, uavcrack test photos), seed
999: `test-NNN.jpg`, `test-NNN.png` (instance ids 1..N) and `truth.json` (px per mm of each ruler drawn).
They do not depend on the model: `--test-set-only` writes them alone (no checkpoint needed), for
`trestle-lab bench-detection --rulers` after a fresh checkout.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import random

import numpy as np
import torch
from PIL import Image

import fit
import ruler_render
from crack_eval import Tally, tiled_probability
from crack_model import CrackNet
from export_crack import update_manifest
from train_ruler import rendered, surfaces

THRESHOLDS = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8]
MIN_AREA = 200


def label(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected labelling with a small union-find (no scipy here)."""
    h, w = mask.shape
    labels = np.zeros((h, w), np.int32)
    parent = [0]

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for y in range(h):
        row = mask[y]
        for x in np.flatnonzero(row):
            neighbours = []
            for dy, dx in ((-1, -1), (-1, 0), (-1, 1), (0, -1)):
                yy, xx = y + dy, x + dx
                if 0 <= yy and 0 <= xx < w and labels[yy, xx]:
                    neighbours.append(labels[yy, xx])
            if not neighbours:
                parent.append(len(parent))
                labels[y, x] = len(parent) - 1
            else:
                roots = sorted({find(n) for n in neighbours})
                labels[y, x] = roots[0]
                for r in roots[1:]:
                    parent[r] = roots[0]
    roots = {}
    out = np.zeros_like(labels)
    for y, x in zip(*np.nonzero(labels)):
        r = find(labels[y, x])
        out[y, x] = roots.setdefault(r, len(roots) + 1)
    return out, len(roots)


def ap50(predictions: list[tuple[float, np.ndarray, int]], truths: dict[int, list[np.ndarray]]) -> float:
    """VOC all-point AP at IoU 0.5: predictions (score, mask, image index), truths per image."""
    total = sum(len(t) for t in truths.values())
    if total == 0:
        return 0.0
    used = {i: [False] * len(t) for i, t in truths.items()}
    tps = []
    for score, mask, image in sorted(predictions, key=lambda p: -p[0]):
        best, best_j = 0.0, -1
        for j, truth in enumerate(truths.get(image, [])):
            inter = np.logical_and(mask, truth).sum()
            iou = inter / max(1, np.logical_or(mask, truth).sum())
            if iou > best:
                best, best_j = iou, j
        if best >= 0.5 and not used[image][best_j]:
            used[image][best_j] = True
            tps.append(1)
        else:
            tps.append(0)
    tp = np.cumsum(tps)
    recall = tp / total
    precision = tp / np.arange(1, len(tps) + 1)
    ap, prev_r = 0.0, 0.0
    for k in range(len(tps)):
        p = precision[k:].max()
        ap += (recall[k] - prev_r) * p
        prev_r = recall[k]
    return float(ap)


def test_set(data: str, out: str, renders: int):
    """Renders the fixed test set into `out` and writes its truth.json; yields, per render, its
    index, the JPEG as the service reads it and its instance ids."""
    os.makedirs(out, exist_ok=True)
    trng = random.Random(999)
    test_surfaces = surfaces(data, "test")
    truth_meta = {}
    for i in range(renders):
        img, mask, scales = ruler_render.render(trng.choice(test_surfaces), trng)
        ids, n = label(mask > 0)
        name = f"test-{i:03d}"
        Image.fromarray(img).save(os.path.join(out, name + ".jpg"), quality=95)
        Image.fromarray(ids.astype(np.uint8)).save(os.path.join(out, name + ".png"))
        truth_meta[name] = {"px_per_mm": scales, "instances": n}
        saved = np.asarray(Image.open(os.path.join(out, name + ".jpg")).convert("RGB"))
        yield i, saved, ids, n
    with open(os.path.join(out, "truth.json"), "w") as f:
        json.dump(truth_meta, f, indent=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default="/tmp/ruler-train/best.pt")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--out", default="models/ruler-seg-effnetlite0.onnx")
    ap.add_argument("--scores", default="models/ruler-seg.scores.json")
    ap.add_argument("--test-out", default="target/ruler-test")
    ap.add_argument("--manifest", default=None)
    ap.add_argument("--renders", type=int, default=60)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--test-set-only", action="store_true",
                    help="only render the test set into --test-out")
    args = ap.parse_args()
    if args.test_set_only:
        for _ in test_set(args.data, args.test_out, args.renders):
            pass
        print(f"{args.renders} test renders in {args.test_out}")
        return
    torch.set_num_threads(args.threads)
    model = CrackNet(classes=2, pretrained=False, encoder="lite0")
    model.load_state_dict(torch.load(args.checkpoint, map_location="cpu"))
    model.eval()

    vrng = random.Random(12345)
    val = [rendered(s, vrng) for s in surfaces(args.data, "val")[:40]]
    run, diff = fit.export_onnx(model, args.out, val[0].image, args.threads)

    val_probs = [(tiled_probability(run, s.image), s.label == 1) for s in val]
    best_t, best_iou = 0.5, -1.0
    for t in THRESHOLDS:
        tally = Tally()
        for p, truth in val_probs:
            tally.add(torch.from_numpy(p >= t), torch.from_numpy(truth))
        iou = tally.scores()["iou"]
        if iou > best_iou:
            best_t, best_iou = t, iou
    print(f"threshold {best_t} (validation IoU {best_iou:.4f})", flush=True)

    tally, predictions, truths = Tally(), [], {}
    # Scored on the JPEG as the service reads it.
    for i, saved, ids, n in test_set(args.data, args.test_out, args.renders):
        p = tiled_probability(run, saved)
        tally.add(torch.from_numpy(p >= best_t), torch.from_numpy(ids > 0))
        truths[i] = [ids == k for k in range(1, n + 1)]
        pred_ids, m = label(p >= best_t)
        for k in range(1, m + 1):
            region = pred_ids == k
            if region.sum() >= MIN_AREA:
                predictions.append((float(p[region].mean()), region, i))
    scores = {k: round(v, 4) for k, v in tally.scores().items() if k in ("iou", "f1_2px", "accuracy")}
    scores["ap50"] = round(ap50(predictions, truths), 4)
    scores["images"] = args.renders
    print("test", scores, flush=True)
    digest = hashlib.sha256(open(args.out, "rb").read()).hexdigest()
    with open(args.scores, "w") as f:
        json.dump({"model": os.path.basename(args.out), "sha256": digest, "threshold": best_t,
                   "validation_iou": round(best_iou, 4), "onnx_vs_torch_max_diff": diff,
                   "min_area": MIN_AREA, "test_renders": args.renders, "seed": 999,
                   "test": scores}, f, indent=1)
        f.write("\n")
    if args.manifest:
        update_manifest(args.manifest, "ruler-seg", digest, best_t, "ruler")


if __name__ == "__main__":
    main()
