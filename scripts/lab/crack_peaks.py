"""How confident the crack model is on the regions that lie on no labelled crack (issue 19: could
a region's peak probability, a high seed, drop the spurious ones?). Each photo of a list like
models/crack-seg.validation.json is run through the model in ONNX Runtime with the service's
tiling (`crack_eval.tiled_probability`), its label read by the list's rule; its regions are the components of the crack probability at or above
the continue threshold that reach the seed threshold somewhere and hold at least 30 px (the
service's hysteresis, before joining). Each region is on a labelled crack when it touches one
(a component of the label after a 7x7 dilation holding at least 30 labelled pixels,
ARCHITECTURE.md). Prints, for each peak threshold, how many regions a filter on it keeps, on a
labelled crack and on none.

    /path/to/venv/bin/python scripts/lab/crack_peaks.py models/crack-seg.validation.json \
        --model models/crack-seg-effnetlite1.onnx

Needs numpy, scipy, Pillow and onnxruntime (the training venv). Validation photos only.
"""
import argparse
import json
import os
import sys

import numpy as np
from PIL import Image
from scipy import ndimage as ndi

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..",
                                "models", "training"))
from crack_eval import tiled_probability  # noqa: E402
from quantize_crack import label, session  # noqa: E402

PEAKS = [0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("files")
    ap.add_argument("--model", default="models/crack-seg-effnetlite1.onnx")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--seed", type=float, default=0.65)
    ap.add_argument("--low", type=float, default=0.5)
    args = ap.parse_args()
    s = session(args.model)
    run = lambda x: s.run(None, {s.get_inputs()[0].name: x})[0]
    square = np.ones((3, 3))
    rows = []
    for sets in json.load(open(args.files)).values():
        for image, lab in sets["pairs"]:
            rgb = np.asarray(Image.open(f"{args.data}/{image}").convert("RGB"))
            p = tiled_probability(run, rgb)
            truth = label(f"{args.data}/{lab}", sets["crack"])
            crack, n = ndi.label(ndi.binary_dilation(truth, np.ones((7, 7))), square)
            big = np.zeros(n + 1, bool)
            big[1:] = ndi.sum(truth, crack, range(1, n + 1)) >= 30
            regions, m = ndi.label(p >= args.low, square)
            for k in range(1, m + 1):
                r = regions == k
                if p[r].max() >= args.seed and r.sum() >= 30:
                    rows.append((float(p[r].max()), bool(big[np.unique(crack[r])].any())))
    peak = np.array([r[0] for r in rows])
    on = np.array([r[1] for r in rows])
    print(f"{len(rows)} regions (seed {args.seed}, continue {args.low})")
    print("| peak at least | kept | on a labelled crack | on none |\n|---|---|---|---|")
    for t in PEAKS:
        k = peak >= t
        print(f"| {t} | {int(k.sum())} | {int((k & on).sum())} | {int((k & ~on).sum())} |")


if __name__ == "__main__":
    main()
