"""Exports the trained crack model to ONNX, checks it against PyTorch, picks the crack threshold
on the validation sets and scores the test sets through ONNX Runtime with the service's tiling.

    python models/training/export_crack.py --checkpoint /tmp/crack-train/best.pt \
        --data ../shared/data --out models/crack-seg-effnetlite1.onnx

Input `image`: float32 [1, 3, H, W], RGB in [0, 1], H and W multiples of 32 (the service
uses 512×512 tiles). Output `logits`: float32 [1, 3, H, W] (background, crack, planking).
Writes the scores to models/crack-seg.scores.json; MODEL_CARD.md quotes them and
`trestle-lab bench detection` recomputes them through the Rust path.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import time

import numpy as np
import torch

import crack_data
import fit
from crack_eval import Tally, tiled_probability
from crack_model import DECODERS, ENCODERS, CrackNet

THRESHOLDS = [0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9]


def threshold_on_validation(model, data: str) -> tuple[float, float]:
    """The best of THRESHOLDS by mean crack IoU over the uavcrack and cfd validation sets
    (uav75's validation photos are its test photos, so they take no part in any choice), and
    that IoU."""
    val = {n: crack_data.load(data, n, "val") for n in ("uavcrack", "cfd")}
    with torch.no_grad():
        probs = {
            n: [(torch.from_numpy(s.label) == crack_data.CRACK,
                 model(torch.from_numpy(s.image.copy()).permute(2, 0, 1).float()[None] / 255.0)
                 .softmax(1)[0, crack_data.CRACK]) for s in samples[::2]]
            for n, samples in val.items()
        }
    best_t, best_iou = 0.5, -1.0
    for t in THRESHOLDS:
        ious = []
        for pairs in probs.values():
            tally = Tally()
            for truth, p in pairs:
                tally.add(p >= t, truth)
            ious.append(tally.scores()["iou"])
        if np.mean(ious) > best_iou:
            best_t, best_iou = t, float(np.mean(ious))
    return best_t, best_iou


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default="/tmp/crack-train/best.pt")
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--out", default="models/crack-seg-effnetlite1.onnx")
    ap.add_argument("--scores", default="models/crack-seg.scores.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--encoder", choices=ENCODERS, default="lite1", help="as trained")
    ap.add_argument("--decoder", choices=DECODERS, default="full", help="as trained")
    ap.add_argument("--manifest", default=None,
                    help="models.toml: its crack-seg table gets the new sha256 and threshold")
    ap.add_argument("--every", type=int, default=1, help="score every n-th test image (a quick look)")
    ap.add_argument("--folds", default=None,
                    help="crack-seg.folds.json (crack_folds.py): take its threshold, chosen on "
                         "the held-out folds, instead of choosing one on the validation sets")
    ap.add_argument("--no-test", action="store_true",
                    help="export and check only (a fold's model), no test scores")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = CrackNet(pretrained=False, encoder=args.encoder, decoder=args.decoder)
    model.load_state_dict(torch.load(args.checkpoint, map_location="cpu"))
    model.eval()

    if args.folds:
        with open(args.folds) as f:
            choice = json.load(f)["choice"]
        best_t, best_iou = choice["threshold"], choice["score"]["mean"]
    else:
        best_t, best_iou = threshold_on_validation(model, args.data)
    what = "mean fold score, crack IoU" if args.folds else "validation IoU"
    print(f"threshold {best_t} ({what} {best_iou:.4f})", flush=True)

    test = {n: crack_data.load(args.data, n, "test") for n in ("uavcrack", "uav75", "cfd")}
    # The check: ONNX against PyTorch on a real test photo.
    run, diff = fit.export_onnx(model, args.out, test["uav75"][0].image, args.threads)
    if args.no_test:
        digest = hashlib.sha256(open(args.out, "rb").read()).hexdigest()
        print(f"sha256 = \"{digest}\"\nthresholds = {{ crack = {best_t} }}")
        if args.manifest:
            update_manifest(args.manifest, "crack-seg", digest, best_t, file=os.path.basename(args.out))
        return

    scores = {}
    for name, samples in test.items():
        t0 = time.time()
        tally = Tally()
        samples = samples[:: args.every]
        for s in samples:
            p = tiled_probability(run, s.image)
            tally.add(torch.from_numpy(p >= best_t), torch.from_numpy(s.label) == crack_data.CRACK)
        scores[name] = {k: round(v, 4) for k, v in tally.scores().items() if k != "images"}
        scores[name]["images"] = len(samples)
        print(name, scores[name], f"{time.time() - t0:.0f} s", flush=True)
    digest = hashlib.sha256(open(args.out, "rb").read()).hexdigest()
    rel = lambda p: os.path.relpath(p, args.data)
    files = {n: {"crack": crack_data.CRACK_RULE[n],
                 "pairs": [[rel(s.image_path), rel(s.label_path)] for s in samples[:: args.every]]}
             for n, samples in test.items()}
    with open(args.scores, "w") as f:
        json.dump({"model": args.out.split("/")[-1], "sha256": digest, "threshold": best_t,
                   ("fold_score" if args.folds else "validation_iou"): round(best_iou, 4),
                   "onnx_vs_torch_max_diff": diff,
                   "tile": 512, "overlap": 64, "test": scores, "test_files": files}, f, indent=1)
        f.write("\n")
    print(f"sha256 = \"{digest}\"\nthresholds = {{ crack = {best_t} }}")
    if args.manifest:
        update_manifest(args.manifest, "crack-seg", digest, best_t, file=os.path.basename(args.out))


def edit_table(path: str, name: str, edit):
    """Rewrites the [[model]] table named `name` of models.toml at `path` as `edit(table)` says,
    with any reference_file and reference_sha256 lines taken out first."""
    text = open(path).read()
    tables = text.split("[[model]]")
    for i, table in enumerate(tables):
        if re.search(rf'^name = "{re.escape(name)}"$', table, re.M):
            table = re.sub(r'^(reference_file|reference_sha256) = ".*"\n', "", table, flags=re.M)
            tables[i] = edit(table)
            break
    else:
        raise SystemExit(f"{path} has no [[model]] named {name}")
    open(path, "w").write("[[model]]".join(tables))
    print(f"updated {path}")


def set_line(table: str, key: str, line: str) -> str:
    """The table with its `key = ...` line replaced by `line` (one line or more)."""
    return re.sub(rf"^{key} = .*$", line.replace("\\", "\\\\"), table, flags=re.M)


def update_manifest(path: str, name: str, digest: str, threshold: float, cls: str = "crack",
                    file: str | None = None):
    """Rewrites the sha256 and the class threshold of the [[model]] table named `name`, and with
    `file` its file. A quantized model made from the old file no longer matches: the table runs
    the new file itself until quantize_crack.py --manifest makes and names a new one."""
    def edit(table):
        if file:
            table = set_line(table, "file", f'file = "{file}"')
        table = set_line(table, "sha256", f'sha256 = "{digest}"')
        return set_line(table, "thresholds", f"thresholds = {{ {cls} = {threshold} }}")

    edit_table(path, name, edit)


if __name__ == "__main__":
    main()
