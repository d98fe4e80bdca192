"""Trains the crack segmentation model on the real data in ../shared/data, on the CPU, in
epochs with a checkpoint after each; run again with the same --work to resume.

    python models/training/train_crack.py --data ../shared/data --work /tmp/crack-train \
        --epochs 40

Each epoch is --steps batches of --batch random 256×256 crops, drawn uavcrack 40 %, uav75
35 %, cfd 25 % (training splits of crack_data.py), with flips, quarter turns, a random scale
(0.75-1.33) and colour jitter. Loss: class-weighted cross-entropy (background 1, crack 3,
planking 1) plus the soft Dice loss of the crack class, so that 1-3 px cracks count.
AdamW, lr 1e-3 (encoder 3e-4), cosine over all epochs after a 1-epoch warm-up. Tensors are
channels-last (the same numbers, 1.22 s against 1.74 s per step of 8 crops here); with --bf16
the forward pass also runs in bfloat16 (CPU autocast; 1.05 s on this AMX / AVX-512 BF16 CPU),
the loss, the weights and validation staying float32. On a CPU without AVX-512 BF16 or AMX
(an AVX2-only AMD EPYC, say) bfloat16 is emulated and much slower: leave it off there. The
shipped model was trained in float32 (see MODEL_CARD.md).
The best epoch by validation crack IoU is kept as best.pt.
With --fold K (0..4) it trains on the other folds of crack_data.fold and, after each epoch,
records the held-out fold's pixel tallies at every threshold of THRESHOLDS in log.jsonl, for
crack_folds.py to choose the epoch and threshold from; --fold all trains on every fold (the
shipped model) and keeps each epoch's weights as epoch-E.pt. --mix sets the shares of the sets.
Two options, off by default (the shipped model was trained without them; MODEL_CARD.md has a
run with both): --keep-width keeps a rescaled crack label as wide as the crack, in place of
marking every pixel a quarter covered, and --dice image takes each crop's own Dice, so crops
of 1-3 px cracks weigh as much as crops of wide ones. A third, --lovasz, puts the Lovász hinge
of the crack class, a surrogate of its IoU, in place of the soft Dice; and --cldice W weighs
the clDice loss (the overlap of soft skeletons, which a crack broken into pieces pays for)
against the soft Dice. --decoder fast trains the cheaper decoder of crack_model.py; with
--teacher MODEL.onnx (the shipped fp32 crack model, say) each crop is also run through that
model in ONNX Runtime and --distil W weighs the cross-entropy of the student's softmax against
the teacher's (pixels weighted by the teacher's class as the labels' are), so that a cheaper
network learns the shipped one's maps as well as the labels; --init-from-teacher starts the
student from the teacher's encoder weights (read back from the ONNX file) instead of ImageNet's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import time

import numpy as np
import torch
import torch.nn.functional as F

import crack_data
import fit
from crack_model import DECODERS, ENCODERS, CrackNet
from crack_eval import evaluate

CROP = 256
WEIGHTS = torch.tensor([1.0, 3.0, 1.0])
MIX = [("uavcrack", 0.40), ("uav75", 0.35), ("cfd", 0.25)]
THRESHOLDS = [round(0.20 + 0.05 * i, 2) for i in range(15)]  # 0.20 .. 0.90
# Soft erosions of the clDice skeleton: cracks are 1-10 px wide at the training crops' scale.
SKELETON_ITERATIONS = 5


def parse_mix(text: str) -> list[tuple[str, float]]:
    """"uavcrack:0.4,uav75:0.35,cfd:0.25" -> [("uavcrack", 0.4), ...]."""
    out = []
    for part in text.split(","):
        name, share = part.split(":")
        if name not in crack_data.SETS:
            raise SystemExit(f"unknown set {name!r} in --mix")
        out.append((name, float(share)))
    return out


@torch.no_grad()
def held_tallies(model, samples, every: int = 1) -> list[list[int]]:
    """Pixel tallies of the crack class over `samples` at each of THRESHOLDS, as
    [tp, fp, fn, predicted, predicted within 2 px, true, true within 2 px]."""
    from crack_eval import Tally, crack_probability

    model.eval()
    tallies = [Tally() for _ in THRESHOLDS]
    for sample in samples[::every]:
        p = crack_probability(model, sample.image)
        truth = torch.from_numpy(sample.label) == crack_data.CRACK
        for t, tally in zip(THRESHOLDS, tallies):
            tally.add(p >= t, truth)
    return [[t.tp, t.fp, t.fn, t.tol_p, t.tol_p_hit, t.tol_r, t.tol_r_hit] for t in tallies]


def augment(sample: crack_data.Sample, rng: random.Random, classes: int = 3,
            keep_width: bool = False):
    """A random crop with flips, quarter turns, a scale and colour jitter. A rescaled pixel is
    crack where the bilinear share of crack reaches 0.25, or with `keep_width` where it
    reaches 1 - 0.5 / min(s, 1): a line then keeps its width in source pixels (s output px)
    when enlarged and stays one pixel wide when shrunk, so 1-3 px labels do not thicken."""
    img = torch.from_numpy(sample.image.copy()).permute(2, 0, 1).float() / 255.0
    lab = torch.from_numpy(sample.label.copy()).long()
    s = math.exp(rng.uniform(math.log(0.75), math.log(1.33)))
    h, w = lab.shape
    nh, nw = max(CROP, round(h * s)), max(CROP, round(w * s))
    if (nh, nw) != (h, w):
        img = F.interpolate(img[None], size=(nh, nw), mode="bilinear", align_corners=False)[0]
        # Thin cracks must survive a downscale: a pixel is crack if any crack falls in it.
        onehot = F.one_hot(lab, classes).permute(2, 0, 1).float()[None]
        soft = F.interpolate(onehot, size=(nh, nw), mode="bilinear", align_corners=False)[0]
        lab = soft.argmax(0)
        share = 1 - 0.5 / min(s, 1.0) if keep_width else 0.25
        lab[soft[crack_data.CRACK] > share] = crack_data.CRACK
    h, w = lab.shape
    y, x = rng.randint(0, h - CROP), rng.randint(0, w - CROP)
    img, lab = img[:, y : y + CROP, x : x + CROP], lab[y : y + CROP, x : x + CROP]
    if rng.random() < 0.5:
        img, lab = img.flip(-1), lab.flip(-1)
    if rng.random() < 0.5:
        img, lab = img.flip(-2), lab.flip(-2)
    k = rng.randint(0, 3)
    img, lab = torch.rot90(img, k, (-2, -1)), torch.rot90(lab, k, (-2, -1))
    # Colour: brightness, contrast, per-channel gain, a little noise.
    img = img * rng.uniform(0.7, 1.3) + rng.uniform(-0.1, 0.1)
    mean = img.mean()
    img = (img - mean) * rng.uniform(0.7, 1.3) + mean
    img = img * torch.tensor([rng.uniform(0.9, 1.1) for _ in range(3)]).view(3, 1, 1)
    img = img + torch.randn_like(img) * rng.uniform(0, 0.03)
    return img.clamp(0, 1), lab


def lovasz_hinge(logits, labels):
    """The Lovász hinge of class 1 over the whole batch (Berman et al., "The Lovász-Softmax
    loss", CVPR 2018): a convex surrogate of 1 - IoU of that class. The margin of a pixel is
    its class-1 logit against the log-sum-exp of the others, log(p / (1 - p))."""
    crack = logits[:, crack_data.CRACK]
    others = torch.cat([logits[:, : crack_data.CRACK], logits[:, crack_data.CRACK + 1 :]], 1)
    margin = (crack - others.logsumexp(1)).reshape(-1)
    truth = (labels == crack_data.CRACK).reshape(-1).float()
    errors = 1 - margin * (2 * truth - 1)
    errors, order = errors.sort(descending=True)
    truth = truth[order]
    # The gradient of the Lovász extension of the Jaccard loss at the sorted errors.
    total = truth.sum()
    jaccard = 1 - (total - truth.cumsum(0)) / (total + (1 - truth).cumsum(0))
    jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return torch.dot(F.relu(errors), jaccard)


def soft_skeleton(x, iterations: int = SKELETON_ITERATIONS):
    """The soft skeleton of maps `x` [N, H, W] in [0, 1] (Shit et al., "clDice", CVPR 2021):
    what each soft erosion removes that its opening does not restore, gathered over
    `iterations` erosions (3x3 min pooling)."""
    x = x[:, None]
    erode = lambda m: -F.max_pool2d(-m, 3, 1, 1)
    dilate = lambda m: F.max_pool2d(m, 3, 1, 1)
    skel = F.relu(x - dilate(erode(x)))
    for _ in range(iterations):
        x = erode(x)
        delta = F.relu(x - dilate(erode(x)))
        skel = skel + F.relu(delta - skel * delta)
    return skel[:, 0]


def cl_dice(p, t):
    """1 - clDice of the crack probability `p` against the label `t` over the batch: the share
    of the predicted skeleton inside the label (topology precision) and of the label's skeleton
    inside the prediction (topology sensitivity), so that a crack broken into pieces costs
    more than the same pixels missed along its edge."""
    sp, st = soft_skeleton(p), soft_skeleton(t)
    precision = ((sp * t).sum() + 1) / (sp.sum() + 1)
    sensitivity = ((st * p).sum() + 1) / (st.sum() + 1)
    return 1 - 2 * precision * sensitivity / (precision + sensitivity)


def loss_fn(logits, labels, weights=WEIGHTS, per_image: bool = False, lovasz: bool = False,
            cldice: float = 0.0):
    """Class-weighted cross-entropy plus the soft Dice loss of class 1 (crack, or ruler): over
    the whole batch, or with `per_image` the mean of each crop's own Dice, so that a crop of
    1-3 px cracks counts as much as one of a wide crack. With `lovasz` the Lovász hinge of
    class 1 takes the place of the Dice. With `cldice` (a weight in [0, 1]) the Dice term is
    (1 - cldice) Dice + cldice clDice (`cl_dice`)."""
    ce = F.cross_entropy(logits, labels, weight=weights)
    if lovasz:
        return ce + lovasz_hinge(logits, labels)
    p = logits.softmax(1)[:, crack_data.CRACK]
    t = (labels == crack_data.CRACK).float()
    dims = (1, 2) if per_image else (0, 1, 2)
    inter = (p * t).sum(dims)
    dice = 1 - (2 * inter + 1) / (p.sum(dims) + t.sum(dims) + 1)
    if cldice:
        return ce + (1 - cldice) * dice.mean() + cldice * cl_dice(p, t)
    return ce + dice.mean()


class Teacher:
    """A trained crack model in ONNX Runtime: its softmax on a batch of crops, one at a time
    (the shipped export has a batch of one)."""

    def __init__(self, path: str, threads: int):
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(path, so)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        out = [self.session.run(None, {"image": crop[None].numpy()})[0] for crop in x]
        return torch.from_numpy(np.concatenate(out)).softmax(1)


# The batch norm that follows each encoder convolution, in EfficientNet-Lite's naming.
BN_AFTER = {"_conv_stem": "_bn0", "_expand_conv": "_bn0", "_depthwise_conv": "_bn1",
            "_project_conv": "_bn2"}


def encoder_from_onnx(model, path: str) -> int:
    """Copies the encoder of an exported crack model (an ONNX file, whose convolutions carry
    their batch norms folded in) into `model`'s: each convolution gets the folded weights and
    the batch norm after it becomes the folded bias (scale 1, mean 0, variance 1 - eps), which
    holds only while those batch norms stay in eval mode (`freeze_encoder_norms`). Returns the
    number of convolutions copied."""
    import onnx
    from onnx import numpy_helper
    graph = onnx.load(path).graph
    weights = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    modules = dict(model.named_modules())
    copied = 0
    for node in graph.node:
        parts = node.name.strip("/").split("/")
        if node.op_type != "Conv" or not parts[0].startswith(("_conv_stem", "_blocks")):
            continue
        # The stem is net._conv_stem (batch norm net._bn0); a block's is net._blocks.N.KIND.
        owner, kind = ("net", parts[0]) if parts[0] == "_conv_stem" else (f"net.{parts[0]}", parts[1])
        conv, bn = modules[f"{owner}.{kind}"], modules[f"{owner}.{BN_AFTER[kind]}"]
        w, b = weights[node.input[1]], weights[node.input[2]]
        assert tuple(conv.weight.shape) == w.shape, (owner, kind, conv.weight.shape, w.shape)
        with torch.no_grad():
            conv.weight.copy_(torch.from_numpy(w))
            bn.weight.fill_(1.0)
            bn.bias.copy_(torch.from_numpy(b))
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
        copied += 1
    expected = sum(isinstance(m, torch.nn.Conv2d) for m in model.net.modules())
    if copied != expected:
        raise SystemExit(f"{path}: {copied} encoder convolutions copied of {expected}")
    return copied


def freeze_encoder_norms(model):
    """The encoder's batch norms in eval mode (their statistics kept), the rest as it is."""
    for m in model.net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()


def distil_loss(logits, teacher, weights=WEIGHTS):
    """Cross-entropy of the student's softmax against the teacher's, each pixel weighted by
    the weight of the teacher's most probable class."""
    w = weights[teacher.argmax(1)]
    return (-(teacher * logits.log_softmax(1)).sum(1) * w).sum() / w.sum()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="../shared/data")
    ap.add_argument("--work", default="/tmp/crack-train")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the forward pass")
    ap.add_argument("--dice", choices=["batch", "image"], default="batch",
                    help="soft Dice over the whole batch or per crop")
    ap.add_argument("--encoder", choices=ENCODERS, default="lite1",
                    help="the EfficientNet-Lite encoder (export with the same --encoder); "
                         "the shipped model is lite1")
    ap.add_argument("--lovasz", action="store_true",
                    help="the Lovász hinge of the crack class in place of the soft Dice")
    ap.add_argument("--cldice", type=float, default=0.0,
                    help="weight of the clDice loss (topology) against the soft Dice, 0..1")
    ap.add_argument("--keep-width", action="store_true",
                    help="rescaled labels keep the crack width (see augment)")
    ap.add_argument("--fold", default=None,
                    help="0..4: train on the other folds and score this one; all: every fold")
    ap.add_argument("--mix", default=None, help='shares, e.g. "uavcrack:0.4,uav75:0.35,cfd:0.25"')
    ap.add_argument("--decoder", choices=DECODERS, default="full",
                    help="the decoder of crack_model.py (export with the same --decoder)")
    ap.add_argument("--teacher", default=None, help="an ONNX crack model to distil from")
    ap.add_argument("--distil", type=float, default=1.0, help="weight of the teacher's term")
    ap.add_argument("--init-from-teacher", action="store_true",
                    help="start from the teacher's encoder (same --encoder), its batch norms "
                         "frozen, in place of the ImageNet weights")
    args = ap.parse_args()
    mix = parse_mix(args.mix) if args.mix else MIX
    torch.set_num_threads(args.threads)
    os.makedirs(args.work, exist_ok=True)
    if args.fold is None:
        train = {name: crack_data.load(args.data, name, "train") for name, _ in mix}
        val = {n: crack_data.load(args.data, n, "val") for n in ("uavcrack", "cfd", "uav75")}
    else:
        k = None if args.fold == "all" else int(args.fold)
        parts = {n: crack_data.fold(args.data, n, k) for n in ("uavcrack", "cfd", "uav75")}
        train = {name: parts[name][0] for name, _ in mix}
        val = {n: held for n, (_, held) in parts.items() if held}
    print({k: len(v) for k, v in train.items()}, {k: len(v) for k, v in val.items()}, flush=True)

    model = CrackNet(encoder=args.encoder, decoder=args.decoder).to(
        memory_format=torch.channels_last)
    teacher = Teacher(args.teacher, args.threads) if args.teacher else None
    if args.init_from_teacher:
        if not args.teacher:
            raise SystemExit("--init-from-teacher needs --teacher")
        print(f"encoder from {args.teacher}: {encoder_from_onnx(model, args.teacher)} "
              "convolutions", flush=True)
    opt, base = fit.optimiser(model)
    log_path = os.path.join(args.work, "log.jsonl")
    start, best = fit.resume(args.work, model, opt)
    total = args.epochs * args.steps
    for epoch in range(start, args.epochs):
        rng = random.Random(args.seed * 100003 + epoch)
        model.train()
        if args.init_from_teacher:
            freeze_encoder_norms(model)
        t0, losses = time.time(), []
        for step in range(args.steps):
            fit.set_rate(opt, base, epoch, epoch * args.steps + step, args.steps, total)
            batch = []
            for _ in range(args.batch):
                name = rng.choices([m[0] for m in mix], [m[1] for m in mix])[0]
                batch.append(augment(rng.choice(train[name]), rng, keep_width=args.keep_width))
            x = torch.stack([b[0] for b in batch]).contiguous(memory_format=torch.channels_last)
            y = torch.stack([b[1] for b in batch])
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
                logits = model(x)
            loss = loss_fn(logits.float(), y, per_image=args.dice == "image", lovasz=args.lovasz,
                           cldice=args.cldice)
            if teacher is not None:
                loss = loss + args.distil * distil_loss(logits.float(), teacher(x.contiguous()))
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        train_s = time.time() - t0
        if args.fold is not None:
            record = {"epoch": epoch, "loss": float(np.mean(losses)), "train_s": round(train_s, 1),
                      "fold": args.fold, "mix": mix, "thresholds": THRESHOLDS,
                      "held": {n: held_tallies(model, v, every=crack_data.SCORE_EVERY.get(n, 1))
                               for n, v in val.items()},
                      "held_images": {n: len(v[:: crack_data.SCORE_EVERY.get(n, 1)])
                                      for n, v in val.items()}}
            print(json.dumps({k: v for k, v in record.items() if k != "held"}), flush=True)
            with open(log_path, "a") as f:
                f.write(json.dumps(record) + "\n")
            # No best.pt: the epoch is chosen over all folds, from epoch-E.pt.
            fit.checkpoint(args.work, model, opt, epoch, 0.0, False)
            torch.save(model.state_dict(), os.path.join(args.work, f"epoch-{epoch}.pt"))
            continue
        scores = {name: evaluate(model, samples, threshold=0.5,
                                 every=crack_data.SCORE_EVERY.get(name, 1))
                  for name, samples in val.items()}
        # The choice of the kept epoch uses uavcrack and cfd validation only; uav75 val is also
        # the uav75 test set, so it is reported, never selected on.
        sel = (scores["uavcrack"]["iou"] + scores["cfd"]["iou"]) / 2
        record = {
            "epoch": epoch, "loss": float(np.mean(losses)), "train_s": round(train_s, 1),
            "val": {k: {m: round(v[m], 4) for m in ("iou", "f1_2px")} for k, v in scores.items()},
            "select": round(sel, 4),
        }
        print(json.dumps(record), flush=True)
        with open(log_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        improved = sel > best
        best = max(best, sel)
        fit.checkpoint(args.work, model, opt, epoch, best, improved)


if __name__ == "__main__":
    main()
