"""Where a segmentation model's time goes (issue 20): ONNX Runtime's own profiler on one
512x512 tile, one intra-op thread and no spinning, as the service runs it. Each node's kernel
time is given to a part of the network by its name: the encoder (`_conv_stem`, `_blocks.N`,
`_swish`; the input's normalisation, `Sub` and `Div`, with it), the LR-ASPP head on the
stride-32 features (`aspp`, `gate`) and the decoder (every other node: the up-sampling stages,
their resizes and concatenations, the last convolution).
Prints each part's median ms per tile over `--runs` runs and the costliest nodes, for each model
given, and with `--out` writes them as JSON. With `--photo WxH` it also times the whole tiled
path on a photo of that size (random pixels; the time does not depend on them), as the
service and `crack_eval.tiled_probability` tile it (512 px, 64 px overlap, mirrored edges,
blended), the models taken in turn `--photo-runs` times, median.

    /path/to/venv/bin/python scripts/lab/ort_profile.py models/crack-seg-effnetlite1.onnx \
        --out docs/bench/crack-model-profile.json

Needs numpy and onnxruntime (the training venv of models/training/requirements.txt). Run it with
nothing else on the machine; compare models only within one run.
"""
import argparse
import collections
import json
import os
import statistics
import sys
import time

import numpy as np
import onnxruntime as ort

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..",
                                "models", "training"))

ENCODER = ("_conv_stem", "_blocks", "_swish", "_bn0")
HEAD = ("aspp", "gate")


def part(node: str) -> str:
    first = node.lstrip("/").split("/")[0]
    if first.startswith(ENCODER) or first.split("_")[0] in ("Sub", "Div"):
        return "encoder"
    if first.startswith(HEAD):
        return "head"
    return "decoder"


def profiled_session(path: str) -> ort.InferenceSession:
    """`quantize_crack.session`'s settings (one thread, no spinning) with the profiler on."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.enable_profiling = True
    so.profile_file_prefix = "/tmp/ort-profile"
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def photo_times(paths: list, width: int, height: int, runs: int) -> dict:
    """Median seconds of the tiled path on one width x height photo, per model, in turn."""
    from crack_eval import tiled_probability
    from quantize_crack import session
    image = np.random.default_rng(0).integers(0, 256, (height, width, 3), dtype=np.uint8)
    sessions = {p: session(p) for p in paths}
    times = {p: [] for p in paths}
    for _ in range(runs):
        for p, s in sessions.items():
            name = s.get_inputs()[0].name
            t = time.perf_counter()
            tiled_probability(lambda x: s.run(None, {name: x})[0], image)
            times[p].append(time.perf_counter() - t)
    return {os.path.basename(p): {"median_s": round(statistics.median(v), 2),
                                  "runs_s": [round(x, 2) for x in v]} for p, v in times.items()}


def profile(path: str, runs: int, tile: int) -> dict:
    s = profiled_session(path)
    x = np.random.default_rng(0).random((1, 3, tile, tile), dtype=np.float32)
    s.run(None, {s.get_inputs()[0].name: x})  # warm-up, left out below
    for _ in range(runs):
        s.run(None, {s.get_inputs()[0].name: x})
    events = json.load(open(s.end_profiling()))
    # Each node's kernel time, given to the run whose span holds it.
    spans = sorted((e["ts"], e["ts"] + e["dur"]) for e in events
                   if e.get("cat") == "Session" and e["name"] == "model_run")
    per_run = [collections.Counter() for _ in spans]
    nodes = collections.Counter()
    for e in events:
        if e.get("cat") != "Node" or not e["name"].endswith("_kernel_time"):
            continue
        name = e["name"][: -len("_kernel_time")]
        k = next((i for i, (a, b) in enumerate(spans) if a <= e["ts"] <= b), None)
        if k is None or k == 0:  # the warm-up
            continue
        per_run[k][part(name)] += e["dur"] / 1000
        nodes[(name, e["args"].get("op_name", "?"))] += e["dur"] / 1000
    runs_seen = per_run[1:]
    parts = {p: round(statistics.median(r.get(p, 0.0) for r in runs_seen), 1)
             for p in ("encoder", "head", "decoder")}
    total = sum(parts.values())
    top = [{"node": n, "op": op, "ms": round(ms / len(runs_seen), 1), "part": part(n)}
           for (n, op), ms in nodes.most_common(12)]
    return {"model": os.path.basename(path), "tile": tile, "runs": len(runs_seen),
            "ms_per_tile": parts, "total_ms": round(total, 1),
            "share": {p: round(v / total, 3) for p, v in parts.items()}, "costliest": top}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--tile", type=int, default=512)
    ap.add_argument("--out", default=None)
    ap.add_argument("--photo", default=None, help="WxH: also time the tiled path on such a photo")
    ap.add_argument("--photo-runs", type=int, default=3)
    args = ap.parse_args()
    from quantize_crack import cpu_name
    info = open("/proc/cpuinfo").read().splitlines()
    flags = set(next((l.split(":", 1)[1].split() for l in info if l.startswith("flags")), []))
    isa = [f for f in ("amx_tile", "avx512_vnni", "avx512f", "avx2") if f in flags]
    out = {"machine": f"{os.cpu_count()} cores, {cpu_name()} ({', '.join(isa) or 'no AVX2'})",
           "models": []}
    for path in args.models:
        r = profile(path, args.runs, args.tile)
        out["models"].append(r)
        print(f"{r['model']}: {r['total_ms']} ms a {args.tile} tile; "
              + ", ".join(f"{p} {v} ms ({100 * r['share'][p]:.0f} %)" for p, v in r["ms_per_tile"].items()))
        for t in r["costliest"][:6]:
            print(f"    {t['ms']:6.1f} ms  {t['part']:8s} {t['op']:12s} {t['node']}")
    if args.photo:
        w, h = (int(v) for v in args.photo.lower().split("x"))
        out["photo"] = {"size": [w, h], "tile": 512, "overlap": 64,
                        "models": photo_times(args.models, w, h, args.photo_runs)}
        for name, t in out["photo"]["models"].items():
            print(f"{name}: {t['median_s']} s a {w}x{h} photo (median of {args.photo_runs}: {t['runs_s']})")
    if args.out:
        json.dump(out, open(args.out, "w"), indent=1)
        open(args.out, "a").write("\n")


if __name__ == "__main__":
    main()
