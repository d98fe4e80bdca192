"""The real crack data in ../shared/data as training, validation and test sets.

Splits (fixed, by source photo, so no test pixel was seen in training):
- uavcrack: the 2,618 tiles come from 7 drone photos and overlap (a sliding window), so the
  split is by the file-name prefix. Test: ckjx2mkml000l…, ckjx2uwnc000m…; validation:
  ckjx269ru000k…; training: the other four photos. All three of the original train/val/test
  folders are pooled first.
- uav75: train_img is training, val_img is validation and test (the set's own split; its
  photos are only 45).
- cfd (CrackForest): the 118 labelled photos sorted by name; every fourth (index % 4 == 3) is
  test, every eighth of the rest validation, the others training.

Folds (`fold`, for choosing the threshold, the epoch and the mix; see MODEL_CARD.md): the
data outside the test sets is cut into FOLDS parts, each holding one uavcrack source photo,
whole uav75 photo groups and a fifth of the cfd photos, so that a model trained on the other
parts has never seen any of the surface it is scored on.
- uavcrack: the five source photos that are not test, in name order, one per fold.
- uav75: a photo group is the crops of one original photo (DSC00566b…e share DSC00566) joined
  with the photos that show the same surface under a verified homography
  (docs/bench/uav75-pairs.json, models/training/uav75_pairs.py). Groups go, largest first, to
  the fold with the fewest uav75 photos so far. The three training photos that show the
  surface of a test photo (DSC00587 shows DSC00551 at 3.1x; DSC00553 and DSC00565 show
  DSC00560b) are in no fold and are not trained on, so the uav75 test photos are unseen.
- cfd: the photos that are not test, in name order, the i-th in fold i mod FOLDS.

Labels: 0 background, 1 crack, 2 planking (uav75's formwork joints: a learned negative; the
other sets have none, so their non-crack pixels are background).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import numpy as np
from PIL import Image

BACKGROUND, CRACK, PLANKING = 0, 1, 2
CLASSES = ["background", "crack", "planking"]

UAVCRACK_TEST = ("ckjx2mkml000l3968m2ld3z1h", "ckjx2uwnc000m3968wsrc61tv")
UAVCRACK_VAL = ("ckjx269ru000k3968ug5opeg9",)


FOLDS = 5
# Training photos of uav75 showing the surface of a test photo (docs/bench/uav75-pairs.json).
UAV75_SHOWS_TEST = ("DSC00587", "DSC00553", "DSC00565")
# Training pairs of uav75 showing the same surface (the kept pairs of docs/bench/uav75-pairs.json
# between training photos); their photo groups are one group.
UAV75_SAME_SURFACE = (("DSC00552b", "DSC00566d"), ("DSC00552b", "DSC00578"),
                      ("DSC00553", "DSC00565"), ("DSC00558b", "DSC00567"),
                      ("DSC00558b", "DSC00578"), ("DSC00567b", "DSC00587"))


@dataclass
class Sample:
    name: str
    image: np.ndarray  # H×W×3 uint8, RGB
    label: np.ndarray  # H×W uint8, class index
    image_path: str = ""
    label_path: str = ""


def _rgb(path: str) -> np.ndarray:
    return np.asarray(Image.open(path).convert("RGB"), dtype=np.uint8)


def uav75(root: str, split: str) -> list[Sample]:
    folder = "train" if split == "train" else "val"
    out = []
    for img in sorted(glob.glob(os.path.join(root, "uav75", f"{folder}_img", "*.jpg"))):
        stem = os.path.splitext(os.path.basename(img))[0]
        lab = os.path.join(root, "uav75", f"{folder}_lab", stem + ".png")
        if not os.path.exists(lab):
            continue
        r = np.asarray(Image.open(lab).convert("RGBA"))[..., 0]
        label = np.zeros(r.shape, np.uint8)
        label[r == 204] = PLANKING
        label[r == 255] = CRACK
        out.append(Sample(f"uav75/{stem}", _rgb(img), label, img, lab))
    return out


def uavcrack(root: str, split: str) -> list[Sample]:
    out = []
    for img in sorted(glob.glob(os.path.join(root, "uavcrack", "*", "images", "*.jpeg"))):
        stem = os.path.splitext(os.path.basename(img))[0]
        photo = stem.split("_")[0]
        which = "test" if photo in UAVCRACK_TEST else "val" if photo in UAVCRACK_VAL else "train"
        if which != split:
            continue
        mask = os.path.join(os.path.dirname(os.path.dirname(img)), "masks", stem + ".png")
        if not os.path.exists(mask):
            continue
        m = np.asarray(Image.open(mask).convert("L"))
        label = np.where(m >= 128, CRACK, BACKGROUND).astype(np.uint8)
        out.append(Sample(f"uavcrack/{stem}", _rgb(img), label, img, mask))
    return out


def cfd(root: str, split: str) -> list[Sample]:
    masks = sorted(glob.glob(os.path.join(root, "cfd", "masks_png_derived", "*.png")))
    out = []
    rest = 0
    for i, mask in enumerate(masks):
        stem = os.path.splitext(os.path.basename(mask))[0]
        if i % 4 == 3:
            which = "test"
        else:
            which = "val" if rest % 8 == 7 else "train"
            rest += 1
        if which != split:
            continue
        img = os.path.join(root, "cfd", "image", stem + ".jpg")
        if not os.path.exists(img):
            continue
        m = np.asarray(Image.open(mask).convert("L"))
        label = np.where(m >= 128, CRACK, BACKGROUND).astype(np.uint8)
        out.append(Sample(f"cfd/{stem}", _rgb(img), label, img, mask))
    return out


def _uav75_original(stem: str) -> str:
    """The original photo a uav75 crop was cut from: DSC00566d -> DSC00566."""
    return stem.rstrip("abcdefgh")


def uav75_groups(stems: list[str]) -> dict[str, int]:
    """Fold of each uav75 training photo (see the module's text); UAV75_SHOWS_TEST get none."""
    kept = [s for s in stems if s not in UAV75_SHOWS_TEST]
    parent = {s: s for s in kept}

    def find(s):
        while parent[s] != s:
            parent[s] = parent[parent[s]]
            s = parent[s]
        return s

    by_original = {}
    for s in kept:
        by_original.setdefault(_uav75_original(s), []).append(s)
    links = [(v[0], x) for v in by_original.values() for x in v[1:]]
    links += [(a, b) for a, b in UAV75_SAME_SURFACE if a in parent and b in parent]
    for a, b in links:
        parent[find(a)] = find(b)
    groups = {}
    for s in kept:
        groups.setdefault(find(s), []).append(s)
    fold_size = [0] * FOLDS
    out = {}
    for g in sorted(groups.values(), key=lambda g: (-len(g), sorted(g)[0])):
        k = min(range(FOLDS), key=lambda i: (fold_size[i], i))
        fold_size[k] += len(g)
        for s in g:
            out[s] = k
    return out


# Scoring takes every other uavcrack tile: neighbouring tiles overlap by up to half a tile.
SCORE_EVERY = {"uavcrack": 2}


def _source_photo(sample: Sample) -> str:
    """The uavcrack source photo a tile was cut from (its file-name prefix)."""
    return sample.name.split("/")[1].split("_")[0]


def fold(root: str, name: str, k: int | None) -> tuple[list[Sample], list[Sample]]:
    """The data outside the test sets as (train, held): held is fold k, train every other
    fold (k None: every fold, for a model of all the folds; held is then empty). One read of
    the set's files serves both."""
    if name == "uavcrack":
        samples = uavcrack(root, "train") + uavcrack(root, "val")
        photos = sorted({_source_photo(s) for s in samples})
        of = {p: i for i, p in enumerate(photos)}
        key = lambda s: of[_source_photo(s)]
    elif name == "uav75":
        samples = uav75(root, "train")
        groups = uav75_groups([s.name.split("/")[1] for s in samples])
        key = lambda s: groups.get(s.name.split("/")[1])
    else:
        samples = cfd(root, "train") + cfd(root, "val")
        samples.sort(key=lambda s: s.name)
        order = {s.name: i for i, s in enumerate(samples)}
        key = lambda s: order[s.name] % FOLDS
    folds = [key(s) for s in samples]
    train = [s for s, f in zip(samples, folds) if f is not None and f != k]
    held = [s for s, f in zip(samples, folds) if f is not None and f == k]
    return train, held


SETS = {"uavcrack": uavcrack, "uav75": uav75, "cfd": cfd}
# How each set marks a crack pixel in its label file (read the same way by the Rust bench).
CRACK_RULE = {"uavcrack": "luma>=128", "uav75": "red==255", "cfd": "luma>=128"}


def load(root: str, name: str, split: str) -> list[Sample]:
    return SETS[name](root, split)
