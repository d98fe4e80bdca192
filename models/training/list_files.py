"""Writes the photo and label files of one split of crack_data.py's sets, relative to the data
root, in the form of export_crack.py's `test_files`: what `trestle-lab bench-detection --sweep`
reads. The validation list is committed as models/crack-seg.validation.json, so that the
settings chosen on it can be chosen again without Python:

    python models/training/list_files.py --data ../shared/data --split val \\
        --sets uavcrack cfd > models/crack-seg.validation.json

uav75 has no validation split of its own (its val_img folder is the test set), so the
validation list leaves it out.
"""

from __future__ import annotations

import argparse
import json
import os

import crack_data


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--split", choices=["train", "val", "test"], required=True)
    ap.add_argument("--sets", nargs="+", default=list(crack_data.SETS))
    args = ap.parse_args()
    out = {}
    for name in args.sets:
        rel = lambda p: os.path.relpath(p, args.data)
        pairs = [[rel(s.image_path), rel(s.label_path)] for s in crack_data.load(args.data, name, args.split)]
        out[name] = {"crack": crack_data.CRACK_RULE[name], "pairs": pairs}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
