"""Reassembles uavcrack's source photos from their 256x256 tiles, with their crack masks.

The tiles of one source photo (file-name prefix before `_`) are crops of it at integer
offsets, numbered in no spatial order. Every pair of tiles is registered by phase correlation;
a pair is a neighbour where the correlation peak stands out (true neighbours peak near 0.3,
unrelated tiles near 0.02) and the overlapping pixels agree. Positions follow a maximum
spanning tree of the neighbour graph from one tile; every other neighbour edge must agree with
them to the pixel, or the script stops. Each connected group of tiles becomes one photo and its
mask (the OR of the tile masks), written to OUT/images (RGBA: transparent where no tile covers
the photo's bounding box) and OUT/masks, and OUT/sources.json lists
them in the form `trestle-lab simulate --source` reads (paths relative to OUT's parent).

    python models/training/reassemble_uavcrack.py --data ../shared/data \\
        --prefixes ckjx2mkml000l3968m2ld3z1h ckjx2uwnc000m3968wsrc61tv --out ../uavcrack-sources

Needs numpy and Pillow. The default prefixes are the crack model's two test photos.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import re

import numpy as np
from PIL import Image

TEST_PREFIXES = ["ckjx2mkml000l3968m2ld3z1h", "ckjx2uwnc000m3968wsrc61tv"]
PEAK = 0.08
MAX_MEAN_ABS_DIFF = 6.0
MIN_OVERLAP = 32 * 32


def tiles(data: str, prefix: str):
    out = {}
    for f in glob.glob(os.path.join(data, "uavcrack", "*", "images", f"{prefix}_*.jpeg")):
        n = int(re.search(r"_(\d+)\.jpeg$", f).group(1))
        mask = f.replace(os.sep + "images" + os.sep, os.sep + "masks" + os.sep)[: -len(".jpeg")] + ".png"
        out[n] = (f, mask)
    return out


def overlap_diff(a, b, dx, dy):
    """Mean |a - b| where b, shifted by (dx, dy) in a's frame, overlaps a; None if too small."""
    h, w = a.shape
    x0, x1 = max(0, dx), min(w, w + dx)
    y0, y1 = max(0, dy), min(h, h + dy)
    if (x1 - x0) * (y1 - y0) < MIN_OVERLAP:
        return None
    return float(np.abs(a[y0:y1, x0:x1] - b[y0 - dy : y1 - dy, x0 - dx : x1 - dx]).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--prefixes", nargs="+", default=TEST_PREFIXES)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    os.makedirs(os.path.join(args.out, "images"), exist_ok=True)
    os.makedirs(os.path.join(args.out, "masks"), exist_ok=True)
    listed = []
    for prefix in args.prefixes:
        found = tiles(args.data, prefix)
        keys = sorted(found)
        rgb = {k: np.asarray(Image.open(found[k][0]).convert("RGB")) for k in keys}
        gray = {k: rgb[k].astype(np.float32).mean(axis=2) for k in keys}
        mask = {k: np.asarray(Image.open(found[k][1]).convert("L")) >= 128 for k in keys}
        spec = {}
        for k in keys:
            g = gray[k] - gray[k].mean()
            spec[k] = np.fft.fft2(g)
        edges = []  # (peak, i, j, dx, dy): tile j lies at (dx, dy) in tile i's frame
        for a, i in enumerate(keys):
            for j in keys[a + 1 :]:
                r = spec[i] * np.conj(spec[j])
                r /= np.abs(r) + 1e-9
                c = np.fft.ifft2(r).real
                peak = float(c.max())
                if peak < PEAK:
                    continue
                py, px = np.unravel_index(int(c.argmax()), c.shape)
                best = None
                for dx in {px, px - 256}:
                    for dy in {py, py - 256}:
                        d = overlap_diff(gray[i], gray[j], dx, dy)
                        if d is not None and (best is None or d < best[0]):
                            best = (d, dx, dy)
                if best is not None and best[0] <= MAX_MEAN_ABS_DIFF:
                    edges.append((peak, i, j, best[1], best[2]))
        # Maximum spanning forest (Kruskal), then positions by walking it.
        parent = {k: k for k in keys}

        def root(k):
            while parent[k] != k:
                parent[k] = parent[parent[k]]
                k = parent[k]
            return k

        tree = {k: [] for k in keys}
        for peak, i, j, dx, dy in sorted(edges, reverse=True):
            ri, rj = root(i), root(j)
            if ri != rj:
                parent[ri] = rj
                tree[i].append((j, dx, dy))
                tree[j].append((i, -dx, -dy))
        pos = {}
        groups = []
        for start in keys:
            if start in pos:
                continue
            pos[start] = (0, 0)
            group, stack = [start], [start]
            while stack:
                k = stack.pop()
                for n, dx, dy in tree[k]:
                    if n not in pos:
                        pos[n] = (pos[k][0] + dx, pos[k][1] + dy)
                        group.append(n)
                        stack.append(n)
            groups.append(group)
        bad = [(i, j) for _, i, j, dx, dy in edges if (pos[j][0] - pos[i][0], pos[j][1] - pos[i][1]) != (dx, dy) and root(i) == root(j)]
        if bad:
            raise SystemExit(f"{prefix}: {len(bad)} neighbour pairs disagree with the placement, e.g. {bad[:3]}")
        groups = sorted(groups, key=len, reverse=True)
        print(f"{prefix}: {len(keys)} tiles, {len(edges)} neighbour pairs, groups of {[len(g) for g in groups]}")
        for g, group in enumerate(groups):
            if len(group) < 4:
                continue
            xs = [pos[k][0] for k in group]
            ys = [pos[k][1] for k in group]
            x0, y0 = min(xs), min(ys)
            w, h = max(xs) - x0 + 256, max(ys) - y0 + 256
            acc = np.zeros((h, w, 3), np.float64)
            cnt = np.zeros((h, w), np.float64)
            m = np.zeros((h, w), bool)
            for k in group:
                x, y = pos[k][0] - x0, pos[k][1] - y0
                acc[y : y + 256, x : x + 256] += rgb[k]
                cnt[y : y + 256, x : x + 256] += 1
                m[y : y + 256, x : x + 256] |= mask[k]
            covered = cnt > 0
            # RGBA: alpha 0 where no tile covers the box (`simulate --layout native` lays its
            # plain ground there and flies no photo that is mostly over it).
            img = np.zeros((h, w, 4), np.uint8)
            img[covered, :3] = (acc[covered] / cnt[covered][:, None]).round().astype(np.uint8)
            img[covered, 3] = 255
            name = f"{prefix}-{g}"
            Image.fromarray(img).save(os.path.join(args.out, "images", name + ".png"))
            Image.fromarray((m * 255).astype(np.uint8)).save(os.path.join(args.out, "masks", name + ".png"))
            print(f"  {name}: {w}x{h}, {len(group)} tiles, {covered.mean():.0%} of the box covered")
            base = os.path.basename(os.path.normpath(args.out))
            listed.append([f"{base}/images/{name}.png", f"{base}/masks/{name}.png"])
    with open(os.path.join(args.out, "sources.json"), "w") as f:
        json.dump({"uavcrack": {"crack": "red==255", "pairs": listed}}, f, indent=1)


if __name__ == "__main__":
    main()
