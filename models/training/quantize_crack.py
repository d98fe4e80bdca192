"""Static INT8 quantization of the crack model (issue 20), and its comparison with fp32.

QDQ format, per-channel int8 weights, uint8 activations, calibrated (MinMax) on 512×512 crops
of the training photos (crack_data's train split; no validation or test photo). The comparison
runs both models through ONNX Runtime with the service's tiling on a list of labelled photos
(`--compare`, a list like models/crack-seg.validation.json): crack IoU, precision, recall and
F1 at 2 px at the manifest's threshold, and the median time of one 512×512 tile on one thread.
The decision (ship only if F1 at 2 px drops by at most 0.01) is made on the validation list;
the test list is read once after.

    python models/training/quantize_crack.py --data ../shared/data --out target/crack-int8.onnx \
        --compare models/crack-seg.validation.json

Needs the training venv (numpy, Pillow, torch, onnx, onnxruntime).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import time

import numpy as np
import onnxruntime as ort
import torch
from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                      QuantType, quantize_static)
from PIL import Image

import crack_data
from crack_eval import Tally, tiled_probability

REPO = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")


class Crops(CalibrationDataReader):
    def __init__(self, data: str, n: int, seed: int):
        rng = random.Random(seed)
        samples = []
        for name in ("uav75", "uavcrack", "cfd"):
            samples += crack_data.load(data, name, "train")
        rng.shuffle(samples)
        self.batches = []
        for s in samples[:n]:
            img = s.image
            h, w = img.shape[:2]
            reps = (max(1, -(-512 // h)), max(1, -(-512 // w)), 1)
            img = np.tile(img, reps)
            h, w = img.shape[:2]
            y, x = rng.randint(0, h - 512), rng.randint(0, w - 512)
            crop = img[y:y + 512, x:x + 512].astype(np.float32) / 255.0
            self.batches.append(crop.transpose(2, 0, 1)[None].copy())
        self.it = iter(self.batches)

    def get_next(self):
        b = next(self.it, None)
        return None if b is None else {"image": b}


def session(path: str) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def label(path: str, rule: str) -> np.ndarray:
    img = Image.open(path)
    if rule == "red==255":
        return np.asarray(img.convert("RGBA"))[..., 0] == 255
    return np.asarray(img.convert("L")) >= 128


def compare(models: dict, files: str, data: str, threshold: float) -> dict:
    sets = json.load(open(files))
    out = {}
    for name, path in models.items():
        s = session(path)
        inp = s.get_inputs()[0].name
        run = lambda x: s.run(None, {inp: x})[0]
        tally = Tally()
        for set_ in sets.values():
            for image, lab in set_["pairs"]:
                rgb = np.asarray(Image.open(os.path.join(data, image)).convert("RGB"))
                p = tiled_probability(run, rgb)
                truth = label(os.path.join(data, lab), set_["crack"])
                tally.add(torch.from_numpy(p >= threshold), torch.from_numpy(truth))
        x = np.random.default_rng(0).random((1, 3, 512, 512), dtype=np.float32)
        run(x)
        times = []
        for _ in range(7):
            t = time.perf_counter()
            run(x)
            times.append(time.perf_counter() - t)
        sc = tally.scores()
        sc["tile_ms_median"] = 1000 * statistics.median(times)
        out[name] = sc
        print(name, {k: round(v, 4) for k, v in sc.items()}, flush=True)
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--model", default=os.path.join(REPO, "models/crack-seg-effnetlite1.onnx"))
    ap.add_argument("--out", default="target/crack-int8.onnx")
    ap.add_argument("--crops", type=int, default=64)
    ap.add_argument("--compare", default=None)
    ap.add_argument("--threshold", type=float, default=0.65)
    ap.add_argument("--report", default=None)
    args = ap.parse_args()
    if not os.path.exists(args.out):
        t = time.time()
        quantize_static(args.model, args.out, Crops(args.data, args.crops, 20), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
        print(f"quantized in {time.time() - t:.0f} s: {args.out}", flush=True)
    if args.compare:
        result = compare({"fp32": args.model, "int8": args.out}, args.compare, args.data, args.threshold)
        if args.report:
            json.dump({"list": args.compare, "threshold": args.threshold, "scores": result},
                      open(args.report, "w"), indent=1)


if __name__ == "__main__":
    main()
