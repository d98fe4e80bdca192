"""Static INT8 quantization of the crack model (issue 20), and its comparison with fp32.

QDQ format, per-channel int8 weights (7-bit by default, `reduce_range`), uint8 activations, calibrated (MinMax) on 512×512 crops
of the training photos (crack_data's train split; no validation or test photo). The comparison
runs both models through ONNX Runtime with the service's tiling on a list of labelled photos
(`--compare`, a list like models/crack-seg.validation.json): crack IoU, precision, recall and
F1 at 2 px at the manifest's threshold, and the median time of one 512×512 tile on one thread.
The decision (ship only if F1 at 2 px drops by at most 0.01) is made on the validation list;
the test list is read once after.

    python models/training/quantize_crack.py --data ../shared/data --out target/crack-int8.onnx \
        --compare models/crack-seg.validation.json --report docs/bench/val-crack-int8.json

Shipping (`--test`, after the decision on `--compare`'s validation photos; refused with exit
status 1 where INT8 loses more than 0.01 of F1 at 2 px there): the test sets of crack-seg.scores.json (its `test_files`) are scored by both
models; the scores, the two files' hashes and the tile times go into that file's `int8` section,
and with `--manifest` the crack-seg table of models.toml runs the quantized file, with the fp32
file as its `reference_file` (what `detection.full_precision` runs).

    python models/training/quantize_crack.py --data ../shared/data \
        --out models/crack-seg-effnetlite1-int8.onnx --compare models/crack-seg.validation.json \
        --test models/crack-seg.scores.json --manifest models/models.toml

Needs the training venv (numpy, Pillow, torch, onnx, onnxruntime).
"""
from __future__ import annotations

import argparse
import hashlib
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
from export_crack import edit_table, set_line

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


def compare(models: dict, sets: dict, data: str, threshold: float, per_set: bool = False,
            timing: bool = True) -> dict:
    """Both models on the labelled photos of `sets` (name -> {crack, pairs}): scores pooled over
    every set, and with `per_set` each set's own, and the median time of one tile."""
    out = {}
    for name, path in models.items():
        s = session(path)
        inp = s.get_inputs()[0].name
        run = lambda x: s.run(None, {inp: x})[0]
        pooled, tallies = Tally(), {}
        for set_name, set_ in sets.items():
            tally = tallies[set_name] = Tally()
            for image, lab in set_["pairs"]:
                rgb = np.asarray(Image.open(os.path.join(data, image)).convert("RGB"))
                p = torch.from_numpy(tiled_probability(run, rgb) >= threshold)
                truth = torch.from_numpy(label(os.path.join(data, lab), set_["crack"]))
                pooled.add(p, truth)
                tally.add(p, truth)
        sc = tally_scores(pooled, sum(len(v["pairs"]) for v in sets.values()))
        if timing:
            x = np.random.default_rng(0).random((1, 3, 512, 512), dtype=np.float32)
            run(x)
            times = []
            for _ in range(7):
                t = time.perf_counter()
                run(x)
                times.append(time.perf_counter() - t)
            sc["tile_ms_median"] = round(1000 * statistics.median(times), 1)
        if per_set:
            sc["sets"] = {n: tally_scores(t, len(sets[n]["pairs"])) for n, t in tallies.items()}
        out[name] = sc
        print(name, sc, flush=True)
    return out


def tally_scores(tally: Tally, images: int) -> dict:
    sc = {k: round(v, 4) for k, v in tally.scores().items()}
    sc["images"] = images
    return sc


def sha256(path: str) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def cpu_name() -> str:
    for line in open("/proc/cpuinfo"):
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def update_manifest(path: str, name: str, file: str, digest: str, reference: str, reference_digest: str):
    """The [[model]] table `name` lists `file`, with `reference` as its full-precision original."""
    def edit(table):
        table = set_line(table, "file", f'file = "{file}"\nreference_file = "{reference}"')
        return set_line(table, "sha256", f'sha256 = "{digest}"\nreference_sha256 = "{reference_digest}"')

    edit_table(path, name, edit)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--model", default=os.path.join(REPO, "models/crack-seg-effnetlite1.onnx"))
    ap.add_argument("--out", default="target/crack-int8.onnx")
    ap.add_argument("--crops", type=int, default=64)
    ap.add_argument("--compare", default=None)
    ap.add_argument("--threshold", type=float, default=0.65)
    ap.add_argument("--report", default=None)
    ap.add_argument("--full-range", dest="reduce_range", action="store_false",
                    help="8-bit weights (default 7-bit, reduce_range: on CPUs without VNNI, "
                         "AVX2 only, the u8s8 kernels saturate int16 sums with 8-bit weights, and "
                         "the masks widen: precision at 2 px 0.777 against fp32's 0.835 on a "
                         "validation subset, 0.846 with 7-bit weights)")
    ap.add_argument("--decided", default=None,
                    help="a --report of the validation comparison of these two files, instead of "
                         "running it again (--compare)")
    ap.add_argument("--rescore-fp32", action="store_true",
                    help="--test scores fp32 again instead of taking the export's test scores")
    ap.add_argument("--no-timing", dest="timing", action="store_false",
                    help="leave out the tile times (when other work shares the machine)")
    ap.add_argument("--test", default=None,
                    help="crack-seg.scores.json: score its test files, write its int8 section")
    ap.add_argument("--manifest", default=None,
                    help="models.toml: crack-seg runs --out, with --model as its reference")
    args = ap.parse_args()
    if not os.path.exists(args.out):
        t = time.time()
        quantize_static(args.model, args.out, Crops(args.data, args.crops, 20), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, reduce_range=args.reduce_range)
        print(f"quantized in {time.time() - t:.0f} s: {args.out}", flush=True)
    models = {"fp32": args.model, "int8": args.out}
    validation = None
    if args.decided:
        decided = json.load(open(args.decided))
        if decided["sha256"] != {n: sha256(p) for n, p in models.items()}:
            raise SystemExit(f"{args.decided} compared other model files")
        args.compare, validation = decided["list"], decided["scores"]
    elif args.compare:
        validation = compare(models, json.load(open(args.compare)), args.data, args.threshold,
                             timing=args.timing)
        if args.report:
            json.dump({"list": args.compare, "threshold": args.threshold, "machine": cpu_name(),
                       "sha256": {n: sha256(p) for n, p in models.items()}, "scores": validation},
                      open(args.report, "w"), indent=1)
    if args.test:
        # The decision, on validation photos: the quantized model ships only if F1 at 2 px drops
        # by at most 0.01 there.
        if validation is None:
            raise SystemExit("--test needs --compare or --decided: the decision is made on "
                             "validation photos")
        drop = validation["fp32"]["f1_2px"] - validation["int8"]["f1_2px"]
        if drop > 0.01:
            raise SystemExit(f"INT8 loses {drop:.4f} of F1 at 2 px on validation: not shipped")
        scores = json.load(open(args.test))
        if scores["sha256"] != sha256(args.model):
            raise SystemExit(f"{args.test} scores another fp32 model than {args.model}")
        # fp32's test scores are the export's (export_crack.py, the same tiling through ONNX
        # Runtime), unless --rescore-fp32: the test sets are read by the quantized model alone.
        run = models if args.rescore_fp32 else {"int8": args.out}
        result = compare(run, scores["test_files"], args.data, scores["threshold"], per_set=True,
                         timing=args.timing)
        if not args.rescore_fp32:
            result["fp32"] = {"sets": scores["test"], "from": "export_crack.py"}
        scores["int8"] = {
            "model": os.path.basename(args.out), "sha256": sha256(args.out),
            "calibration": f"{args.crops} crops of 512x512 from the training photos (MinMax), "
                           f"{'7' if args.reduce_range else '8'}-bit weights",
            "validation": {"list": os.path.basename(args.compare), "fp32_f1_2px": validation["fp32"]["f1_2px"],
                           "int8_f1_2px": validation["int8"]["f1_2px"]},
            "machine": cpu_name(), "fp32": result["fp32"], "int8": result["int8"],
        }
        with open(args.test, "w") as f:
            json.dump(scores, f, indent=1)
            f.write("\n")
        if args.manifest:
            update_manifest(args.manifest, "crack-seg", os.path.basename(args.out), sha256(args.out),
                            os.path.basename(args.model), sha256(args.model))


if __name__ == "__main__":
    main()
