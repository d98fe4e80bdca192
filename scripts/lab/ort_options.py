"""ONNX Runtime's own options for the detection models, timed (issue 20, "the runtime's own
options"): graph optimization level, tiles batched per run, and intra-op threads, for each model
file given, on random 512x512 tiles (time does not depend on the pixels). Prints the median of
`--runs` timed runs per setting, in ms per tile, and writes them as JSON with `--out`.

The service runs one session per CPU worker with one intra-op thread and no spinning, one tile
per run, at ORT_ENABLE_ALL; each other setting here is that one with one thing changed. Two
workers on two cores are compared with one two-thread session by running two processes' worth
of work: "2 sessions x 1 thread" times two sessions side by side, each on its own thread.

    /path/to/venv/bin/python scripts/lab/ort_options.py models/crack-seg-effnetlite1.onnx \
        models/crack-seg-effnetlite1-int8.onnx models/ruler-seg-effnetlite0.onnx \
        --out docs/bench/ort-options.json
    /path/to/venv/bin/python scripts/lab/ort_options.py models/crack-seg-effnetlite1.onnx \
        models/crack-seg-effnetlite1-int8.onnx --alternate 4 --runs 3

Needs numpy, onnx and onnxruntime (the training venv of models/training/requirements.txt). Run it
with nothing else on the machine.
"""
import argparse
import json
import os
import statistics
import threading
import time

import numpy as np
import onnxruntime as ort

LEVELS = {
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
}


def session(path, level="all", threads=1):
    so = ort.SessionOptions()
    so.graph_optimization_level = LEVELS[level]
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def batched(path):
    """The model with its batch dimension made symbolic (exported with batch 1), where the graph
    allows it; None where it does not run so."""
    import onnx
    m = onnx.load(path)
    for v in list(m.graph.input) + list(m.graph.output):
        v.type.tensor_type.shape.dim[0].dim_param = "N"
    out = f"/tmp/{os.path.basename(path)}.batched.onnx"
    onnx.save(m, out)
    return out


def per_tile(s, batch, runs):
    name = s.get_inputs()[0].name
    x = np.random.default_rng(0).random((batch, 3, 512, 512), dtype=np.float32)
    s.run(None, {name: x})
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        s.run(None, {name: x})
        times.append((time.perf_counter() - t) * 1000 / batch)
    return statistics.median(times)


def side_by_side(path, runs):
    """Two one-thread sessions, each on its own thread at once: ms per tile of the pair's
    throughput (wall time of both over the tiles both ran)."""
    sessions = [session(path) for _ in range(2)]
    name = sessions[0].get_inputs()[0].name
    x = np.random.default_rng(0).random((1, 3, 512, 512), dtype=np.float32)
    for s in sessions:
        s.run(None, {name: x})

    def work(s):
        for _ in range(runs):
            s.run(None, {name: x})

    t = time.perf_counter()
    threads = [threading.Thread(target=work, args=(s,)) for s in sessions]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return (time.perf_counter() - t) * 1000 / (2 * runs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("models", nargs="+")
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--out", default=None)
    ap.add_argument("--alternate", type=int, default=0,
                    help="instead: the models in turn, this many rounds of --runs tiles each, at "
                         "the service's setting (a machine whose speed drifts compares fairly so)")
    args = ap.parse_args()
    cpuinfo = open("/proc/cpuinfo").read().splitlines()
    cpu = next((l.split(":", 1)[1].strip() for l in cpuinfo if l.startswith("model name")), "unknown CPU")
    flags = next((l.split(":", 1)[1].split() for l in cpuinfo if l.startswith("flags")), [])
    vector = sorted(f for f in flags if f.startswith(("avx512", "amx")) or f in ("avx2", "avx_vnni"))
    result = {"machine": cpu, "cpu_flags": vector, "cores": os.cpu_count(), "runs": args.runs}
    if args.alternate:
        sessions = {os.path.basename(p): session(p) for p in args.models}
        rounds = {n: [] for n in sessions}
        for _ in range(args.alternate):
            for n, s in sessions.items():
                rounds[n].append(round(per_tile(s, 1, args.runs), 1))
        result["ms_per_tile_alternating"] = {
            n: {"rounds": r, "median": statistics.median(r)} for n, r in rounds.items()}
        print(json.dumps(result["ms_per_tile_alternating"]))
    else:
        result["ms_per_tile"] = {}
        measure_options(args, result)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
            f.write("\n")


def measure_options(args, result):
    """Each setting against the service's, per model file."""
    for path in args.models:
        rows = {}
        base = session(path)
        rows["service: all, batch 1, 1 thread"] = per_tile(base, 1, args.runs)
        for level in ("extended", "basic"):
            rows[f"level {level}"] = per_tile(session(path, level), 1, args.runs)
        many = session(batched(path))
        for batch in (2, 4):
            try:
                rows[f"batch {batch}"] = per_tile(many, batch, max(3, args.runs // batch))
            except Exception as e:  # a graph that fixes batch 1 inside
                print(f"batch {batch}: {str(e)[:200]}", flush=True)
        rows["1 session, 2 threads"] = per_tile(session(path, threads=2), 1, args.runs)
        rows["2 sessions x 1 thread, side by side (per tile of both)"] = side_by_side(path, args.runs)
        result["ms_per_tile"][os.path.basename(path)] = {k: round(v, 1) for k, v in rows.items()}
        print(os.path.basename(path), json.dumps(result["ms_per_tile"][os.path.basename(path)], indent=1),
              flush=True)


if __name__ == "__main__":
    main()
