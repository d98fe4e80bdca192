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


SETS = {"uavcrack": uavcrack, "uav75": uav75, "cfd": cfd}
# How each set marks a crack pixel in its label file (read the same way by the Rust bench).
CRACK_RULE = {"uavcrack": "luma>=128", "uav75": "red==255", "cfd": "luma>=128"}


def load(root: str, name: str, split: str) -> list[Sample]:
    return SETS[name](root, split)
