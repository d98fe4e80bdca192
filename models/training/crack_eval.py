"""Crack scores, the same definitions as `trestle-lab bench detection` computes in Rust:

- IoU: crack pixels, TP / (TP + FP + FN), summed over the whole set.
- accuracy: crack pixel accuracy, TP / (TP + FN) (the paper's Table 3 "accuracy").
- pixel_accuracy: all pixels, predicted class == true class (crack vs not crack).
- F1 at 2 px: precision = predicted crack pixels within 2 px (Chebyshev) of a true crack pixel,
  recall = true crack pixels within 2 px of a predicted one; F1 their harmonic mean.

A pixel is crack when the softmax probability of the crack class is >= threshold.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

import crack_data


def dilate(mask: torch.Tensor, px: int) -> torch.Tensor:
    return F.max_pool2d(mask[None, None].float(), 2 * px + 1, stride=1, padding=px)[0, 0] > 0


class Tally:
    def __init__(self):
        self.tp = self.fp = self.fn = self.total = self.correct = 0
        self.tol_p_hit = self.tol_p = self.tol_r_hit = self.tol_r = 0

    def add(self, pred: torch.Tensor, truth: torch.Tensor):
        self.tp += int((pred & truth).sum())
        self.fp += int((pred & ~truth).sum())
        self.fn += int((~pred & truth).sum())
        self.total += truth.numel()
        self.correct += int((pred == truth).sum())
        self.tol_p += int(pred.sum())
        self.tol_p_hit += int((pred & dilate(truth, 2)).sum())
        self.tol_r += int(truth.sum())
        self.tol_r_hit += int((truth & dilate(pred, 2)).sum())

    def beyond_tolerance(self) -> tuple[int, int]:
        """Predicted crack pixels more than 2 px from any true one, and true ones more than
        2 px from any predicted one (what precision and recall at 2 px count against)."""
        return self.tol_p - self.tol_p_hit, self.tol_r - self.tol_r_hit

    def scores(self) -> dict:
        iou = self.tp / max(1, self.tp + self.fp + self.fn)
        p = self.tol_p_hit / max(1, self.tol_p)
        r = self.tol_r_hit / max(1, self.tol_r)
        return {
            "iou": iou,
            "accuracy": self.tp / max(1, self.tp + self.fn),
            "pixel_accuracy": self.correct / max(1, self.total),
            "precision_2px": p,
            "recall_2px": r,
            "f1_2px": 2 * p * r / max(1e-9, p + r),
            "images": 0,
        }


def add_study_args(ap):
    """The arguments of the studies of the shipped model on the test sets (crack_widths.py,
    label_ceiling.py): --model, --data, --threshold, --every, --threads."""
    ap.add_argument("--model", default="models/crack-seg-effnetlite1.onnx", help="an exported crack model")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--threshold", type=float, default=0.65, help="the shipped crack threshold (models.toml)")
    ap.add_argument("--every", type=int, default=4, help="every n-th uavcrack test tile")
    ap.add_argument("--threads", type=int, default=2)


def study_samples(args, name: str) -> list:
    """The test samples of one set for a study: every --every-th tile of uavcrack, all others."""
    return crack_data.load(args.data, name, "test")[:: args.every if name == "uavcrack" else 1]


@torch.no_grad()
def crack_probability(model, image) -> torch.Tensor:
    """Probability of crack for an H×W×3 uint8 image whose sides are multiples of 32."""
    x = torch.from_numpy(image.copy()).permute(2, 0, 1).float()[None] / 255.0
    return model(x).softmax(1)[0, crack_data.CRACK]


def starts(length: int, tile: int, overlap: int) -> list[int]:
    """Tile origins along one side, as crates/trestle-vision/src/detect/ computes them."""
    if length <= tile:
        return [0]
    stride = max(1, tile - overlap)
    n = max(2, -(-(length - overlap) // stride))
    return [round((length - tile) * i / (n - 1)) for i in range(n)]


def ramp(tile: int, overlap: int) -> np.ndarray:
    o = max(1, overlap)
    i = np.arange(tile)
    return np.clip((np.minimum(i, tile - 1 - i) + 0.5) / o, 0.01, 1.0).astype(np.float32)


def mirror(i: np.ndarray, length: int) -> np.ndarray:
    if length == 1:
        return np.zeros_like(i)
    period = 2 * (length - 1)
    m = np.mod(i, period)
    return np.where(m < length, m, period - m)


@torch.no_grad()
def tiled_probability(run, image: np.ndarray, tile: int = 512, overlap: int = 64) -> np.ndarray:
    """Crack probability as the service computes it: mirrored tiles of `tile` px overlapping by
    `overlap`, softmax per tile, blended with edge-ramp weights. `run` maps a float32
    [1, 3, tile, tile] RGB array in [0, 1] to logits [1, C, tile, tile]."""
    h, w = image.shape[:2]
    overlap = min(overlap, tile // 2)
    acc = np.zeros((h, w), np.float32)
    weight = np.zeros((h, w), np.float32)
    r = ramp(tile, overlap)
    wt = np.outer(r, r)
    for y0 in starts(h, tile, overlap):
        for x0 in starts(w, tile, overlap):
            ys = mirror(np.arange(y0, y0 + tile), h)
            xs = mirror(np.arange(x0, x0 + tile), w)
            crop = image[ys][:, xs].astype(np.float32) / 255.0
            logits = run(crop.transpose(2, 0, 1)[None].copy())[0]
            e = np.exp(logits - logits.max(0, keepdims=True))
            p = e[crack_data.CRACK] / e.sum(0)
            th, tw = min(tile, h - y0), min(tile, w - x0)
            acc[y0 : y0 + th, x0 : x0 + tw] += (wt * p)[:th, :tw]
            weight[y0 : y0 + th, x0 : x0 + tw] += wt[:th, :tw]
    return acc / np.maximum(weight, 1e-12)


@torch.no_grad()
def evaluate(model, samples, threshold: float = 0.5, every: int = 1, tiled: bool = False) -> dict:
    """Scores on `samples`; `tiled` runs them through the service's tiling instead of whole."""
    model.eval()
    tally = Tally()
    n = 0
    run = lambda x: model(torch.from_numpy(x)).numpy()
    for sample in samples[::every]:
        if tiled:
            p = torch.from_numpy(tiled_probability(run, sample.image))
        else:
            p = crack_probability(model, sample.image)
        tally.add(p >= threshold, torch.from_numpy(sample.label) == crack_data.CRACK)
        n += 1
    s = tally.scores()
    s["images"] = n
    return s
