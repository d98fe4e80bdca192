"""How wide each test set draws its cracks, and how wide a model draws them: the mean width of
the crack masks, labelled and predicted, per test set (the model card's width table).

    python models/training/crack_widths.py --model models/crack-seg-effnetlite1.onnx \
        --data ../shared/data --threshold 0.65

The width of a mask is 2 · area / boundary, with the boundary counted in pixel edges between
crack and non-crack: a strip of width w and length L has area w·L and about 2·L boundary
edges, so a straight 1 px line along a pixel row is 1 and a 13 px band about 13. A diagonal or
ragged line has more edges per pixel and comes out thinner (a diagonal 1 px staircase is about
0.5), so compare the labelled and the predicted width of one set, not widths across sets. The
prediction runs through the service's tiling (crack_eval.tiled_probability), as export_crack.py
scores it.
"""

from __future__ import annotations

import argparse

import numpy as np

import crack_data
import fit
from crack_eval import add_study_args, study_samples, tiled_probability


def area_and_boundary(mask: np.ndarray) -> tuple[int, int]:
    """Crack pixels and the pixel edges between crack and non-crack (the image border counts)."""
    m = np.pad(mask.astype(np.int8), 1)
    edges = int(np.abs(np.diff(m, axis=0)).sum() + np.abs(np.diff(m, axis=1)).sum())
    return int(mask.sum()), edges


def main():
    ap = argparse.ArgumentParser()
    add_study_args(ap)
    args = ap.parse_args()
    run = fit.onnx_runner(args.model, args.threads)
    print("| test set | images | label width (px) | predicted width (px) |")
    print("|---|---|---|---|")
    for name in ("uavcrack", "uav75", "cfd"):
        samples = study_samples(args, name)
        label, pred = np.zeros(2), np.zeros(2)
        for s in samples:
            label += area_and_boundary(s.label == crack_data.CRACK)
            pred += area_and_boundary(tiled_probability(run, s.image) >= args.threshold)
        width = lambda a: 2 * a[0] / max(1.0, a[1])
        print(f"| {name} | {len(samples)} | {width(label):.2f} | {width(pred):.2f} |", flush=True)


if __name__ == "__main__":
    main()
