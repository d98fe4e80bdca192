"""Rulers and gauges on photos of a camera's full size (4000×3000 by default): the set that
measures the ruler model at a reduced scale (models.toml `max_side`; issue 20). The training and
test renders are 512×512, where no reduced scale applies; a 12 MP inspection photo is the case.

Each render is one real surface photo (cropped to the photo's aspect, enlarged to its size)
with one or two rulers or gauges drawn at 1.5–8 px/mm: a 12 MP frame 4000 px across shows
0.5–2.7 m of wall. `--split val` draws on the validation surfaces (for choosing `max_side`),
`--split test` on the test surfaces (read once, with the choice made). Writes what
`trestle-lab bench-detection --rulers` reads: NAME.jpg, NAME.png (instance ids) and truth.json.

    python models/training/ruler_photos.py --split val --out target/ruler-photos-val
    python models/training/ruler_photos.py --split test --out target/ruler-photos-test

Needs numpy and Pillow (the training venv of requirements.txt).
"""
from __future__ import annotations

import argparse
import json
import os
import random

import numpy as np
from PIL import Image

import ruler_render
from export_ruler import label
from train_ruler import surfaces


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--split", choices=["val", "test"], required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--renders", type=int, default=30)
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--px-per-mm", type=float, nargs=2, default=[1.5, 8.0])
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    rng = random.Random({"val": 4000, "test": 4001}[args.split])
    pool = surfaces(args.data, args.split)
    truth = {}
    for i in range(args.renders):
        s = rng.choice(pool)
        h, w = s.shape[:2]
        ch = min(h, int(w * args.height / args.width))
        cw = int(ch * args.width / args.height)
        crop = s[(h - ch) // 2:(h - ch) // 2 + ch, (w - cw) // 2:(w - cw) // 2 + cw]
        big = np.asarray(Image.fromarray(crop).resize((args.width, args.height), Image.BICUBIC))
        img, mask, scales = ruler_render.render(big.copy(), rng, tuple(args.px_per_mm))
        ids, n = label(mask > 0)
        name = f"{args.split}-{i:03d}"
        Image.fromarray(img).save(os.path.join(args.out, name + ".jpg"), quality=92)
        Image.fromarray(ids.astype(np.uint8)).save(os.path.join(args.out, name + ".png"))
        truth[name] = {"px_per_mm": scales, "instances": n}
        print(name, n, [round(x, 2) for x in scales], flush=True)
    with open(os.path.join(args.out, "truth.json"), "w") as f:
        json.dump(truth, f, indent=1)


if __name__ == "__main__":
    main()
