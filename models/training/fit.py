"""What the crack and ruler trainings and exports share: the optimiser and its schedule,
checkpoints that make a run resumable, and the ONNX export with its check against PyTorch."""

from __future__ import annotations

import math
import os

import numpy as np
import torch


def optimiser(model):
    """AdamW, lr 1e-3 for the head and 3e-4 for the (pretrained) encoder; the base rates."""
    enc = [p for n, p in model.named_parameters() if n.startswith("net.")]
    dec = [p for n, p in model.named_parameters() if not n.startswith("net.")]
    opt = torch.optim.AdamW([{"params": enc, "lr": 3e-4}, {"params": dec, "lr": 1e-3}],
                            weight_decay=1e-4)
    return opt, [g["lr"] for g in opt.param_groups]


def set_rate(opt, base, epoch: int, it: int, steps: int, total: int):
    """One epoch of linear warm-up, then a cosine over all `total` steps."""
    scale = (it + 1) / steps if epoch == 0 else 0.5 * (1 + math.cos(math.pi * it / total))
    for g, lr in zip(opt.param_groups, base):
        g["lr"] = lr * scale


def resume(work: str, model, opt) -> tuple[int, float]:
    """The next epoch and the best selection score so far (0 and -1 for a fresh run)."""
    path = os.path.join(work, "last.pt")
    if not os.path.exists(path):
        return 0, -1.0
    state = torch.load(path, map_location="cpu")
    model.load_state_dict(state["model"])
    opt.load_state_dict(state["opt"])
    print(f"resumed after epoch {state['epoch']}, best {state['best']:.4f}", flush=True)
    return state["epoch"] + 1, state["best"]


def checkpoint(work: str, model, opt, epoch: int, best: float, improved: bool):
    """Keeps best.pt (the selected epoch) and last.pt (to resume), each written atomically."""
    if improved:
        torch.save(model.state_dict(), os.path.join(work, "best.pt.tmp"))
        os.replace(os.path.join(work, "best.pt.tmp"), os.path.join(work, "best.pt"))
    path = os.path.join(work, "last.pt")
    torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": epoch,
                "best": best}, path + ".tmp")
    os.replace(path + ".tmp", path)


def onnx_runner(path: str, threads: int):
    """ONNX Runtime on the CPU for a segmentation export: float32 [1, 3, H, W] -> logits."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    return lambda x: session.run(None, {"image": x})[0]


def export_onnx(model, path: str, sample: np.ndarray, threads: int):
    """Exports with H and W dynamic (opset 17), then checks ONNX Runtime against PyTorch on
    `sample` (H×W×3 uint8). Returns the runner (float32 [1, 3, H, W] -> logits) and the largest
    logit difference."""
    model.eval()
    torch.onnx.export(
        model, torch.rand(1, 3, 512, 512), path, input_names=["image"], output_names=["logits"],
        dynamic_axes={"image": {2: "height", 3: "width"}, "logits": {2: "height", 3: "width"}},
        opset_version=17, dynamo=False,
    )
    run = onnx_runner(path, threads)
    x = sample.astype(np.float32).transpose(2, 0, 1)[None] / 255.0
    with torch.no_grad():
        diff = float(np.abs(run(x) - model(torch.from_numpy(x)).numpy()).max())
    print(f"ONNX vs PyTorch: max |logit difference| = {diff:.2e}", flush=True)
    assert diff < 1e-3, diff
    return run, diff
