"""Training the slow model (ResNet-18, fp32) on generated runway images: the first stage of ``edgecloud-train``.

The run is resumable: a checkpoint (model, optimizer, schedule, step, config) is written every
``--checkpoint-every`` steps and at the end of every epoch, and ``--resume`` continues from it with the same
data order (each epoch's order is a permutation seeded by ``[seed, epoch]``). The training set is rendered
once at start-up (by worker processes, chunk by chunk), at 360x200 like the dataset, and resized by the shared
preprocessing. With ``augment`` > 0 a share of every batch is photometrically jittered
(:mod:`perception.augment`, drawn per step so a resumed run draws the same) with its labels unchanged.

At the end the fp32 state dict is saved with a model card (seed, data size, epochs, resolution, test MSE).
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from perception.augment import PhotometricJitter, training_batch
from perception.dataset import chunk_bounds, render_chunks, render_resized
from perception.models import build_slow, predict_numpy
from perception.preprocess import SLOW_INPUT_SIZE, Preprocessor

__all__ = ["TrainConfig", "progress_bar", "train", "warmup_cosine"]


@dataclass(frozen=True)
class TrainConfig:
    out: str = "runs/train"
    n_train: int = 30_000
    n_val: int = 1_000
    n_test: int = 2_000
    epochs: int = 7
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    height: int = SLOW_INPUT_SIZE[0]
    width: int = SLOW_INPUT_SIZE[1]
    seed: int = 0
    threads: int = 2
    checkpoint_every: int = 200
    #: probability that a training image is photometrically jittered (:class:`perception.augment.PhotometricJitter`);
    #: its label is unchanged (exposure and colour do not move the pose). 0: the images as rendered.
    augment: float = 0.0

    def __post_init__(self) -> None:
        for name in ("n_train", "n_val", "n_test", "epochs", "batch_size", "threads", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if not (self.lr > 0 and self.weight_decay >= 0):
            raise ValueError("lr must be > 0 and weight_decay >= 0")
        if not 0.0 <= self.augment <= 1.0:
            raise ValueError(f"augment must be a probability in [0, 1], got {self.augment}")


def _render(split: str, n: int, seed: int, pre: Preprocessor, label: str, quiet: bool,
            cache: Path | None = None, workers: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Render a split and resize it once: uint8 frames at the model's size, and the targets; with ``cache``,
    kept in that file for a resumed run (reused only for the same split, size, seed and scene). Chunks are
    rendered by ``workers`` processes (every image is seeded by its chunk, so the set is the same for any
    number of workers)."""
    from perception.distill import cached_arrays
    from perception.scenes import default_scene

    def build() -> dict[str, np.ndarray]:
        frames, targets = [], []
        bar = progress_bar(total=n, desc=f"render {label}", unit="img", quiet=quiet)
        jobs = [(split, b, m, seed, ((pre.height, pre.width),)) for b, m in chunk_bounds(0, n)]
        with render_chunks(render_resized, jobs, workers) as results:
            for (small,), y, _ in results:
                frames.append(small)
                targets.append(y)
                bar.update(len(small))
        bar.close()
        return {"x": np.concatenate(frames), "y": np.concatenate(targets)}

    if cache is None:
        data = build()
    else:
        meta = {"split": split, "n": n, "seed": seed, "size": [pre.height, pre.width], "scene": default_scene()}
        data = cached_arrays(cache, build, meta)
    return data["x"], data["y"]


def progress_bar(*, total: int, desc: str, unit: str, quiet: bool) -> Any:
    """The training stages' progress bar (tqdm on stderr)."""
    from tqdm import tqdm

    # a log file (not a terminal) gets a line every 30 s instead of a redrawn bar
    tty = sys.stderr.isatty()
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, disable=quiet, dynamic_ncols=tty,
                mininterval=0.1 if tty else 30.0, ascii=not tty)


def warmup_cosine(step: int, total: int, warmup: int) -> float:
    """The learning-rate factor of every training stage: linear warm-up over ``warmup`` steps, then a cosine
    decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def evaluate_mse(model: nn.Module, frames: np.ndarray, targets: np.ndarray, pre: Preprocessor) -> float:
    model.eval()
    pred = predict_numpy(model, pre.normalize(frames))
    return float(np.mean(np.square(pred - targets).sum(axis=1)))


def train(cfg: TrainConfig, *, resume: bool = False, quiet: bool = False,
          max_steps: int | None = None, workers: int = 2) -> dict[str, Any] | None:
    """Train, checkpointing as it goes; returns the training record, or ``None`` when ``max_steps`` stopped
    the run early (the checkpoint then holds it, for ``resume=True``)."""
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    pre = Preprocessor(cfg.height, cfg.width)
    torch.manual_seed(cfg.seed)
    model = build_slow()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = cfg.n_train // cfg.batch_size
    total = steps_per_epoch * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, total, cfg.warmup_steps))
    step, history = 0, []
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        saved = TrainConfig(**json.loads(ck["config"]))
        if saved != cfg:
            raise ValueError(f"--resume: the checkpoint was made with another configuration: {saved}")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step, history = int(ck["step"]), json.loads(ck["history"])
        print(f"resuming at step {step} of {total}", file=sys.stderr)

    t0 = time.perf_counter()
    x_train, y_train = _render("train", cfg.n_train, cfg.seed, pre, "train", quiet, out / "data_train.npz", workers)
    x_val, y_val = _render("calibration", cfg.n_val, cfg.seed, pre, "val", quiet, out / "data_val.npz", workers)
    render_s = time.perf_counter() - t0

    def save_checkpoint() -> None:
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "step": step, "config": json.dumps(asdict(cfg)), "history": json.dumps(history)}, tmp)
        tmp.replace(ckpt_path)

    loss_fn = nn.MSELoss()
    jitter = PhotometricJitter(p=cfg.augment) if cfg.augment > 0 else None
    start_step = step
    t_train = time.perf_counter()
    bar = progress_bar(total=total, desc="train", unit="step", quiet=quiet)
    bar.update(step)
    stop_at = total if max_steps is None else min(total, step + max_steps)
    while step < stop_at:
        epoch = step // steps_per_epoch
        order = np.random.default_rng([cfg.seed, epoch]).permutation(cfg.n_train)
        model.train()
        running = []
        for b in range(step % steps_per_epoch, steps_per_epoch):
            idx = np.sort(order[b * cfg.batch_size:(b + 1) * cfg.batch_size])
            x = training_batch(jitter, x_train[idx], pre, (cfg.seed, step, 7))
            y = torch.from_numpy(y_train[idx])
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(model(x), y)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            running.append(loss.item())
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{np.mean(running[-50:]):.4f}", refresh=False)
            if step % cfg.checkpoint_every == 0 or step == stop_at:
                save_checkpoint()
            if step == stop_at and step % steps_per_epoch:
                break
        if step % steps_per_epoch:  # stopped inside an epoch by max_steps
            break
        val = evaluate_mse(model, x_val, y_val, pre)
        history.append({"epoch": epoch + 1, "step": step, "train_mse": float(np.mean(running)) if running else None,
                        "val_mse": val, "elapsed_s": time.perf_counter() - t_train})
        bar.write(f"epoch {epoch + 1}/{cfg.epochs}: train MSE {history[-1]['train_mse']:.5f}, val MSE {val:.5f}")
        save_checkpoint()
    bar.close()
    train_s = time.perf_counter() - t_train
    if step < total:
        print(f"stopped at step {step} of {total}; continue with --resume", file=sys.stderr)
        return None

    x_test, y_test = _render("test", cfg.n_test, cfg.seed, pre, "test", quiet, workers=workers)
    test_mse = evaluate_mse(model, x_test, y_test, pre)
    torch.save(model.state_dict(), out / "resnet18_taxinet_fp32.pt")
    record = {
        "config": asdict(cfg),
        "preprocess": pre.to_dict(),
        "jitter": None if jitter is None else jitter.to_dict(),  # the ranges drawn, with p
        "history": history,
        "test_mse_normalized": test_mse,
        "trivial_test_mse_normalized": float(np.mean(np.square(y_test - y_train.mean(axis=0)).sum(axis=1))),
        "render_s": render_s,
        "train_s": train_s,
        "train_images_per_s": cfg.batch_size * (total - start_step) / max(train_s, 1e-9),
        "torch": torch.__version__,
    }
    (out / "training.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
