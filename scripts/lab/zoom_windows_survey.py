"""The window layout measured on a validation survey: for a simulated hand-held survey (a seed
not reported anywhere), how many of its true overlaps become candidates by the CNN descriptor
alone, the whole photo's top k (either way) with and without each grid's windows' top z (S_zoom,
best window against the other photo whole, either way). Chooses vision::descriptor::REGIONS and
matching.retrieval.zoom_top_k away from the reported surveys (docs/evaluation.md, "Zoomed views").

    cargo run --release --bin trestle-lab -- simulate --mode manual --photos 80 --seed 5 --out target/bench/hand-held-val
    /path/to/venv/bin/python scripts/lab/zoom_windows_survey.py target/bench/hand-held-val

Needs numpy, pillow and onnxruntime (the training venv of models/training/requirements.txt).
"""
import argparse, json, os, time
import numpy as np, onnxruntime as ort
from PIL import Image

ap = argparse.ArgumentParser()
ap.add_argument("survey")
ap.add_argument("--top-k", type=int, default=10, help="matching.retrieval.top_k")
ap.add_argument("--min-overlap", type=float, default=0.3)
args = ap.parse_args()
repo = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
so = ort.SessionOptions(); so.intra_op_num_threads = 2
s = ort.InferenceSession(os.path.join(repo, "models/descriptor-effnetlite0-gem.onnx"), so,
                         providers=["CPUExecutionProvider"])
inp = s.get_inputs()[0].name
GRIDS = {"q4": [(0.5, [0, 0.5])], "h9": [(0.5, [0, 0.25, 0.5])], "t4": [(0.6, [0, 0.4])],
         "t9": [(0.4, [0, 0.3, 0.6])], "t4+q4": [(0.6, [0, 0.4]), (0.5, [0, 0.5])]}

def desc(im):
    a = np.asarray(im.resize((448, 448), Image.BOX), np.float32) / 255.0
    v = s.run(None, {inp: a.transpose(2, 0, 1)[None]})[0].ravel()
    return v / np.linalg.norm(v)

def windows(im, grid):
    W, H = im.size
    return [im.crop((int(ox * W), int(oy * H), int((ox + side) * W), int((oy + side) * H)))
            for side, offs in grid for oy in offs for ox in offs]

names = sorted(os.listdir(os.path.join(args.survey, "photos")))
ims = {n: Image.open(os.path.join(args.survey, "photos", n)).convert("RGB") for n in names}
t = time.time()
whole = np.stack([desc(ims[n]) for n in names])
print(f"{len(names)} photos, whole descriptor {1000 * (time.time() - t) / len(names):.0f} ms a photo")
idx = {n: i for i, n in enumerate(names)}
truth = [(idx[p["a"]], idx[p["b"]]) for p in json.load(open(os.path.join(args.survey, "overlaps.json")))["pairs"]
         if p["overlap"] >= args.min_overlap]
N = len(names)

def tops(score, k):
    """Each photo's k best others by a score matrix (diagonal excluded), as a set of pairs."""
    sc = score.copy(); np.fill_diagonal(sc, -np.inf)
    out = set()
    for i in range(N):
        for j in np.argsort(-sc[i])[:k]:
            out.add((min(i, j), max(i, j)))
    return out

ww = whole @ whole.T
base = tops(ww, args.top_k)
found = lambda cands: sum(1 for a, b in truth if (min(a, b), max(a, b)) in cands)
print(f"{len(truth)} true overlaps (overlap >= {args.min_overlap}); whole top {args.top_k}: "
      f"{found(base)} of them as candidates, {len(base)} pairs")
print("| windows | model runs a photo | zoom top z | true overlaps found | pairs | added true / added |")
print("|---|---|---|---|---|---|")
for g, grid in GRIDS.items():
    reg = [np.stack([desc(r) for r in windows(ims[n], grid)]) for n in names]
    # S_zoom[i][j]: best window of i against j whole, or of j against i.
    wz = np.stack([(r @ whole.T).max(axis=0) for r in reg])
    zoom = np.maximum(wz, wz.T)
    for z in (1, 3, 5):
        c = base | tops(zoom, z)
        added = c - base
        print(f"| {g} | {1 + sum(len(o) ** 2 for _, o in grid)} "
              f"| {z} | {found(c)} | {len(c)} | {found(added)} / {len(added)} |", flush=True)
