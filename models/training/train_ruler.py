"""Trains the ruler model: the crack network's architecture with two classes (background,
ruler), on rulers and crack-width gauges rendered onto the real surface photos
(ruler_render.py; no real ruler photos were available). CPU, epochs, resumable.

    python models/training/train_ruler.py --data ../shared/data --work /tmp/ruler-train --epochs 8

Each epoch is --steps batches of --batch 256×256 crops of freshly rendered 512×512 images on
training surfaces (uav75 train, cfd train, uavcrack train); validation is 40 fixed renders on
the validation surfaces. Loss: cross-entropy (1, 2) plus the soft Dice loss of the ruler class.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import time

import numpy as np
import torch

import crack_data
import fit
import ruler_render
from crack_eval import evaluate
from crack_model import CrackNet
from train_crack import augment, loss_fn

WEIGHTS = torch.tensor([1.0, 2.0])
SIZE = 512


def surfaces(root: str, split: str) -> list[np.ndarray]:
    """Real surface photos, as 512×512 (smaller ones mirrored up, larger ones cropped)."""
    out = []
    for name in ("uav75", "cfd", "uavcrack"):
        samples = crack_data.load(root, name, split)
        if name == "uavcrack":
            samples = samples[::8]
        for s in samples:
            img = s.image
            reps = (math.ceil(SIZE / img.shape[0]), math.ceil(SIZE / img.shape[1]), 1)
            out.append(np.tile(img, reps)[:SIZE, :SIZE] if min(img.shape[:2]) < SIZE else img[:SIZE, :SIZE])
    return out


def rendered(surface: np.ndarray, rng: random.Random) -> crack_data.Sample:
    img, mask, _ = ruler_render.render(surface, rng)
    return crack_data.Sample("rendered", img, mask.astype(np.uint8))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--work", default="/tmp/ruler-train")
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.work, exist_ok=True)
    train = surfaces(args.data, "train")
    vrng = random.Random(12345)
    val = [rendered(s, vrng) for s in surfaces(args.data, "val")[:40]]
    print(f"{len(train)} training surfaces, {len(val)} validation renders", flush=True)
    model = CrackNet(classes=2, encoder="lite0")
    opt, base = fit.optimiser(model)
    start, best = fit.resume(args.work, model, opt)
    total = args.epochs * args.steps
    for epoch in range(start, args.epochs):
        rng = random.Random(7 * 100003 + epoch)
        model.train()
        t0, losses = time.time(), []
        for step in range(args.steps):
            fit.set_rate(opt, base, epoch, epoch * args.steps + step, args.steps, total)
            batch = [augment(rendered(rng.choice(train), rng), rng, classes=2)
                     for _ in range(args.batch)]
            x = torch.stack([b[0] for b in batch])
            y = torch.stack([b[1] for b in batch])
            loss = loss_fn(model(x), y, WEIGHTS)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        score = evaluate(model, val, threshold=0.5)
        record = {"epoch": epoch, "loss": float(np.mean(losses)), "train_s": round(time.time() - t0, 1),
                  "val_iou": round(score["iou"], 4)}
        print(json.dumps(record), flush=True)
        with open(os.path.join(args.work, "log.jsonl"), "a") as f:
            f.write(json.dumps(record) + "\n")
        improved = score["iou"] > best
        best = max(best, score["iou"])
        fit.checkpoint(args.work, model, opt, epoch, best, improved)


if __name__ == "__main__":
    main()
