"""Training the fast tier: a ResNet-18 student distilled from the slow model, with a head that ranks its own gap.

The student (:class:`perception.fast_tier.FastTierNet`) sees the frame at a reduced resolution (54x96 by
default, 0.6 of the slow model's side) and learns two things from the slow model's outputs
``y_slow`` on the same frames:

* the regression, by MSE to ``y_slow`` (distillation: Lemma 1's gap ``L(y_fast, y_slow)`` is the loss);
* a score ``s`` per frame that orders frames by their realized gap ``e = ||y_fast - y_slow||^2`` (computed
  on the fly from the student's current answer, without gradient). ``gap_loss="rank"`` is a RankNet loss
  over the pairs of a batch whose log gaps differ by more than ``rank_margin``, plus a light MSE that keeps
  ``s`` near ``log e``; ``"nll"`` is the negative log-likelihood of ``e`` under an exponential law of mean
  ``exp(s)``, a proper scoring rule whose minimizer is ``log E[e | x]``. The score's gradient reaches the trunk
  with weight ``gap_weight`` (0 detaches it), so the trunk learns features of difficulty, not only of pose.

With several views (the frame and its mirror image by default; ``views`` names them, see
:func:`perception.fast_tier.view_kinds`) the answer is the views' mean. ``view_loss="answer"`` fits
that mean to ``y_slow``, which leaves each view free to carry an offset that the other cancels (the shipped
tier's views are each about 0.2 from the slow model in normalized MSE, their mean 0.004); ``"each"`` fits
every view's answer to ``y_slow`` (the mean of their squared errors), so that each view is a model of the
frame on its own and their disagreement is the spread of a two-member ensemble. The score ranks the
answer's gap either way. ``condition_weights`` (for example ``{"night": 2.0}``) weighs a condition's frames
in the regression loss (the batch's weighted mean), where the student and its teacher differ most; the
score's loss is unweighted.

Training runs in two phases: ``epochs`` in float, then ``qat_epochs`` quantization-aware (fake quantization
in the trunk, observers and batch-norm statistics frozen for the last half), then the trunk is converted to
int8. Every image is rendered once, resized for both models, and cached with the teacher's outputs in
``OUT/data_*.npz`` (chunk by chunk in ``OUT/data_*.parts/`` while it renders, so an interrupted render
resumes); each epoch's order is a permutation seeded by ``[seed, epoch]``; checkpoints make the run resumable
at any step with the same result.

Images: the student trains on the train split, is monitored (never selected) on a validation range of the
calibration split; the selector's calibration uses another, disjoint range (see :mod:`perception.pipeline`).
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from perception.augment import PhotometricJitter, training_batch
from perception.dataset import chunk_bounds, render_chunks, render_resized
from perception.fast_tier import FastTierNet, convert_fast_tier, prepare_qat, view_kinds
from perception.preprocess import FAST_INPUT_SIZE, Preprocessor
from perception.runway import CONDITIONS
from perception.train import progress_bar, warmup_cosine

__all__ = ["DistillConfig", "condition_weight", "distill", "distillation_set", "gap_loss_fn", "regression_loss",
           "validate_fast_tier"]


@dataclass(frozen=True)
class DistillConfig:
    out: str = "runs/models/fast"
    n_train: int = 60_000
    train_start: int = 0
    n_val: int = 2_000
    val_start: int = 1_000
    epochs: int = 3
    qat_epochs: int = 1
    batch_size: int = 128
    lr: float = 2e-3
    qat_lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 200
    height: int = FAST_INPUT_SIZE[0]
    width: int = FAST_INPUT_SIZE[1]
    gap_loss: Literal["rank", "nll"] = "rank"
    gap_weight: float = 0.01
    rank_margin: float = 0.25
    hidden: int = 128
    #: the views of every frame (:func:`perception.fast_tier.view_kinds`; a count 1 or 2 is read as before)
    views: tuple[str, ...] = ("frame", "mirror")
    #: with several views, what the regression fits to the teacher: ``"answer"`` (the views' mean) or ``"each"``
    view_loss: Literal["answer", "each"] = "answer"
    #: weight of each condition's frames in the regression loss (the batch's weighted mean; a condition not
    #: named weighs 1): where the tier and its teacher differ most, for example ``{"night": 2.0}``
    condition_weights: dict[str, float] = field(default_factory=dict)
    #: probability that a training image is photometrically jittered (:class:`perception.augment.PhotometricJitter`);
    #: its target stays the teacher's answer on the clean image
    augment: float = 0.0
    seed: int = 0
    init_seed: int | None = None
    threads: int = 2
    workers: int = 2
    checkpoint_every: int = 200

    def __post_init__(self) -> None:
        for name in ("n_train", "n_val", "epochs", "batch_size", "threads", "workers", "checkpoint_every", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.qat_epochs < 0 or self.train_start < 0 or self.val_start < 0:
            raise ValueError("qat_epochs, train_start and val_start must be >= 0")
        if self.seed < 0 or (self.init_seed is not None and self.init_seed < 0):
            raise ValueError(f"seed and init_seed must be >= 0, got {self.seed} and {self.init_seed}")
        if not (self.lr > 0 and self.qat_lr > 0 and self.weight_decay >= 0 and self.gap_weight >= 0):
            raise ValueError("lr and qat_lr must be > 0; weight_decay and gap_weight >= 0")
        object.__setattr__(self, "views", view_kinds(self.views))  # frozen: normalized once, here
        if not 0.0 <= self.augment <= 1.0:
            raise ValueError(f"augment must be a probability in [0, 1], got {self.augment}")
        if self.gap_loss not in ("rank", "nll"):
            raise ValueError(f"gap_loss must be 'rank' or 'nll', got {self.gap_loss!r}")
        if self.view_loss not in ("answer", "each"):
            raise ValueError(f"view_loss must be 'answer' or 'each', got {self.view_loss!r}")
        if self.n_train < self.batch_size:
            raise ValueError("n_train must be at least one batch")
        unknown = sorted(set(self.condition_weights) - set(CONDITIONS))
        if unknown:
            raise ValueError(f"condition weights name unknown condition(s) {unknown}; known: {', '.join(CONDITIONS)}")
        bad = {k: w for k, w in self.condition_weights.items() if not (w > 0 and math.isfinite(w))}
        if bad:
            raise ValueError(f"condition weights must be finite and > 0, got {bad}")


def distillation_set(
    teacher: Callable[[NDArray[np.float32]], NDArray[np.float32]], teacher_pre: Preprocessor,
    student_pre: Preprocessor, split: str, start: int, n: int, *, seed: int = 0, workers: int = 2,
    desc: str = "render", quiet: bool = False, parts: Path | None = None,
) -> dict[str, NDArray[Any]]:
    """Render images ``start .. start + n`` of ``split``; the student's inputs and the teacher's outputs.

    Returns ``x`` (``uint8``, the student's size), ``y_slow`` and ``y_true`` (normalized) and ``condition``.
    Chunks are rendered by ``workers`` processes while this one runs the teacher (a single chunk, in this
    process: :func:`perception.dataset.render_chunks`). With ``parts`` (a folder), every finished chunk is
    kept there, so an interrupted render resumes from the chunks it has; the caller keys the folder to the
    set's parameters (:func:`cached_arrays`).
    """
    sizes = ((teacher_pre.height, teacher_pre.width), (student_pre.height, student_pre.width))
    bounds = chunk_bounds(start, n)  # chunk-aligned, so each render is one chunk
    keys = ("x", "y_slow", "y_true", "condition")
    chunks: dict[int, dict[str, NDArray[Any]]] = {}
    if parts is not None:
        parts.mkdir(parents=True, exist_ok=True)
        for b, m in bounds:
            f = parts / f"{b:09d}_{m}.npz"
            if f.is_file():
                with np.load(f, allow_pickle=False) as z:
                    chunks[b] = {k: z[k] for k in keys}
    bar = progress_bar(total=n, desc=desc, unit="img", quiet=quiet)
    bar.update(sum(len(c["x"]) for c in chunks.values()))
    todo = [(b, m) for b, m in bounds if b not in chunks]
    with render_chunks(render_resized, [(split, b, m, seed, sizes) for b, m in todo], workers) as results:
        for (b, m), ((big, small), targets, conds) in zip(todo, results, strict=True):
            y_slow = teacher(teacher_pre.normalize(big)).astype(np.float32)
            chunk: dict[str, NDArray[Any]] = {"x": small, "y_slow": y_slow, "y_true": targets.astype(np.float32),
                                              "condition": conds}
            if parts is not None:
                tmp = parts / f"{b:09d}_{m}.tmp.npz"
                np.savez(tmp, **chunk)  # type: ignore[arg-type]
                tmp.replace(parts / f"{b:09d}_{m}.npz")
            chunks[b] = chunk
            bar.update(len(small))
    bar.close()
    return {k: np.concatenate([chunks[b][k] for b, _ in bounds]) for k in keys}


def cached_arrays(path: Path, build: Callable[[], dict[str, NDArray[Any]]], meta: dict[str, Any], *,
                resumable: bool = False) -> dict[str, Any]:
    """``build()``, kept in ``path`` with ``meta`` and reused while ``meta`` is the same (a file that cannot be
    read as such a cache is built again).

    With ``resumable``, ``build`` may keep partial work in :func:`_parts_dir` ``(path)``: the folder is
    emptied when its ``meta`` differs, and removed once the whole set is written.
    """
    meta = json.loads(json.dumps(meta))  # tuples become lists, as they come back from the file
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                if json.loads(str(z["meta"])) == meta:
                    return {k: z[k] for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError):
            pass  # unreadable, or not one of these caches: built again
    parts = _parts_dir(path)
    if resumable:
        stamp = parts / "meta.json"
        if parts.is_dir() and (not stamp.is_file() or json.loads(stamp.read_text()) != meta):
            shutil.rmtree(parts)
        parts.mkdir(parents=True, exist_ok=True)
        stamp.write_text(json.dumps(meta))
    data = build()
    path.parent.mkdir(parents=True, exist_ok=True)  # a new output folder: made after the work, not before
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, meta=np.asarray(json.dumps(meta)), **data)  # type: ignore[arg-type]
    tmp.replace(path)
    if resumable:
        shutil.rmtree(parts, ignore_errors=True)
    return data


def _parts_dir(path: Path) -> Path:
    """Where the set cached in ``path`` keeps its finished chunks while it is being rendered."""
    return path.with_suffix(".parts")


def gap_loss_fn(kind: str, s: torch.Tensor, e: torch.Tensor, margin: float) -> torch.Tensor:
    """The score's loss for realized gaps ``e`` (no gradient through ``e``)."""
    t = torch.log(e + 1e-8)
    if kind == "nll":
        v = s.clamp(-25.0, 10.0)
        return (v + e * torch.exp(-v)).mean() - (t + 1).mean()  # the constant makes the minimum 0
    ds = s[:, None] - s[None, :]
    dt = t[:, None] - t[None, :]
    mask = dt > margin
    rank = F.softplus(-ds[mask]).mean() if bool(mask.any()) else s.sum() * 0
    return rank + 0.05 * F.mse_loss(s, t)


def regression_loss(model: FastTierNet, x: torch.Tensor, y_slow: torch.Tensor, view_loss: str, *,
                    detach_gap: bool, weight: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The answer's squared gap to the teacher ``(n,)``, the regression loss to minimize and the gap score.

    The loss is the mean gap of the answer (``view_loss="answer"``) or of every view's answer (``"each"``);
    with per-frame weights ``weight`` ``(n,)``, their weighted mean."""
    ys, s = model.both_views(x, detach_gap=detach_gap)
    err = (ys.mean(dim=0) - y_slow).square().sum(dim=1)
    per_frame = (ys - y_slow).square().sum(dim=2).mean(dim=0) if view_loss == "each" else err
    if weight is None:
        return err, per_frame.mean(), s
    return err, (weight * per_frame).sum() / weight.sum(), s


def condition_weight(conditions: NDArray[Any], weights: dict[str, float]) -> NDArray[np.float32]:
    """Each frame's weight in the regression loss: its condition's in ``weights``, else 1.

    Raises:
        ValueError: ``weights`` names a condition that none of the frames has (a misspelt name would
            otherwise weigh nothing, silently).
    """
    present = sorted(str(c) for c in np.unique(conditions))
    unknown = sorted(set(weights) - set(present))
    if unknown:
        raise ValueError(f"condition weights name {unknown}, which no training frame has (they have {present})")
    w = np.ones(len(conditions), np.float32)
    for name, value in weights.items():
        w[conditions == name] = value
    return w


def _outputs(model: FastTierNet, x: NDArray[np.uint8], pre: Preprocessor, batch: int = 256) -> NDArray[np.float32]:
    model.eval()
    out = []
    with torch.inference_mode():
        for i in range(0, len(x), batch):
            out.append(model(torch.from_numpy(pre.normalize(x[i:i + batch]))).numpy())
    return np.concatenate(out)


def _val_figures(out: NDArray[np.float32], data: dict[str, NDArray[Any]]) -> dict[str, float]:
    from selector.ranking import headroom_recovered, spearman

    y, s = out[:, :2].astype(np.float64), out[:, 2].astype(np.float64)
    e = np.square(y - data["y_slow"]).sum(axis=1)
    return {"mse_to_slow": float(e.mean()), "mse_to_true": float(np.square(y - data["y_true"]).sum(axis=1).mean()),
            "score_spearman": spearman(s, e), "score_headroom": headroom_recovered(s, e)}


def validate_fast_tier(weights: str | Path, data_val: str | Path, cfg: DistillConfig) -> dict[str, float]:
    """The int8 fast tier's figures on its cached validation images, computed by the current code."""
    from perception.fast_tier import load_fast_tier

    with np.load(data_val, allow_pickle=False) as z:
        val = {k: z[k] for k in z.files if k != "meta"}
    model = load_fast_tier(weights, hidden=cfg.hidden, views=cfg.views)
    return _val_figures(_outputs(model, val["x"], Preprocessor(cfg.height, cfg.width)), val)


def distill(cfg: DistillConfig, teacher_path: str | Path, teacher_pre: Preprocessor, *, resume: bool = False,
            quiet: bool = False, max_steps: int | None = None) -> dict[str, Any] | None:
    """Train, quantize and save the fast tier; returns its record, or ``None`` when ``max_steps`` stopped it."""
    from perception.models import load_slow, predict_numpy, quantization_warnings_filtered, weights_identity
    from perception.scenes import default_scene

    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    pre = Preprocessor(cfg.height, cfg.width)
    teacher_model = load_slow(teacher_path)

    def teacher(x: NDArray[np.float32]) -> NDArray[np.float32]:
        return predict_numpy(teacher_model, x, batch_size=64)

    t0 = time.perf_counter()
    # keyed on the teacher's weights, not their path: another run with the same teacher reuses the images
    meta = {"teacher": weights_identity(teacher_path), "teacher_pre": teacher_pre.to_dict(), "pre": pre.to_dict(),
            "seed": cfg.seed, "scene": default_scene()}
    train = cached_arrays(out / "data_train.npz", lambda: distillation_set(
        teacher, teacher_pre, pre, "train", cfg.train_start, cfg.n_train, seed=cfg.seed, workers=cfg.workers,
        desc="render train", quiet=quiet, parts=_parts_dir(out / "data_train.npz")),
        meta | {"split": "train", "start": cfg.train_start, "n": cfg.n_train}, resumable=True)
    val = cached_arrays(out / "data_val.npz", lambda: distillation_set(
        teacher, teacher_pre, pre, "calibration", cfg.val_start, cfg.n_val, seed=cfg.seed, workers=cfg.workers,
        desc="render val", quiet=quiet, parts=_parts_dir(out / "data_val.npz")),
        meta | {"split": "calibration", "start": cfg.val_start, "n": cfg.n_val}, resumable=True)
    data_s = time.perf_counter() - t0

    init_seed = cfg.seed if cfg.init_seed is None else cfg.init_seed  # data stay those of ``seed``
    torch.manual_seed(init_seed)
    model = FastTierNet(cfg.hidden, cfg.views, mean=pre.mean, std=pre.std)
    steps_per_epoch = cfg.n_train // cfg.batch_size
    float_steps = steps_per_epoch * cfg.epochs
    total = float_steps + steps_per_epoch * cfg.qat_epochs
    step, history = 0, []

    def make_opt(m: FastTierNet, phase: str) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
        lr = cfg.lr if phase == "float" else cfg.qat_lr
        n = float_steps if phase == "float" else total - float_steps
        warm = cfg.warmup_steps if phase == "float" else 0
        opt = torch.optim.AdamW(m.parameters(), lr=lr, weight_decay=cfg.weight_decay)
        return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, n, warm))

    phase = "float"
    if resume:
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        saved = DistillConfig(**json.loads(ck["config"]))
        if saved != cfg:
            raise ValueError(f"--resume: the checkpoint was made with another configuration: {saved}")
        phase = str(ck["phase"])
        if phase == "qat":
            prepare_qat(model)
        with quantization_warnings_filtered():
            model.load_state_dict(ck["model"])
        opt, sched = make_opt(model, phase)
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        step, history = int(ck["step"]), json.loads(ck["history"])
        print(f"resuming the fast tier at step {step} of {total} ({phase})", file=sys.stderr)
    else:
        opt, sched = make_opt(model, phase)

    def save_checkpoint() -> None:
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "step": step, "phase": phase, "config": json.dumps(asdict(cfg)),
                    "history": json.dumps(history)}, tmp)
        tmp.replace(ckpt_path)

    x_train, y_train = train["x"], torch.from_numpy(train["y_slow"])
    w_train = (torch.from_numpy(condition_weight(train["condition"], cfg.condition_weights))
               if cfg.condition_weights else None)
    jitter = PhotometricJitter(p=cfg.augment) if cfg.augment > 0 else None

    stop_at = total if max_steps is None else min(total, step + max_steps)
    bar = progress_bar(total=total, desc="fast tier", unit="step", quiet=quiet)
    bar.update(step)
    t_train, start_step = time.perf_counter(), step
    qat_freeze_at = float_steps + (total - float_steps) // 2
    running: list[tuple[float, float]] = []
    while step < stop_at:
        if phase == "float" and step >= float_steps:
            phase = "qat"
            prepare_qat(model)
            opt, sched = make_opt(model, phase)
        if phase == "qat" and step >= qat_freeze_at:
            model.apply(torch.ao.quantization.disable_observer)
            model.apply(torch.ao.nn.intrinsic.qat.freeze_bn_stats)
        epoch = step // steps_per_epoch
        order = np.random.default_rng([init_seed, epoch]).permutation(cfg.n_train)
        b = step % steps_per_epoch
        idx = np.sort(order[b * cfg.batch_size:(b + 1) * cfg.batch_size])
        model.train()
        x = training_batch(jitter, x_train[idx], pre, (init_seed, step, 7))
        y_slow = y_train[idx]
        err, reg, s = regression_loss(model, x, y_slow, cfg.view_loss, detach_gap=cfg.gap_weight == 0,
                                      weight=None if w_train is None else w_train[idx])
        gap = gap_loss_fn(cfg.gap_loss, s, err.detach(), cfg.rank_margin)
        loss = reg + cfg.gap_weight * gap if cfg.gap_weight > 0 else reg + gap
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        running.append((reg.item(), gap.item()))
        bar.update(1)
        bar.set_postfix(phase=phase, mse=f"{np.mean([r[0] for r in running[-50:]]):.5f}",
                        gap=f"{np.mean([r[1] for r in running[-50:]]):.3f}", refresh=False)
        if step % cfg.checkpoint_every == 0 or step == stop_at:
            save_checkpoint()
        if step % steps_per_epoch == 0:
            v = _val_figures(_outputs(model, val["x"], pre), val)
            history.append({"epoch": step // steps_per_epoch, "phase": phase, "step": step,
                            "train_mse_to_slow": float(np.mean([r[0] for r in running])),
                            "train_gap_loss": float(np.mean([r[1] for r in running])),
                            "val": v, "elapsed_s": time.perf_counter() - t_train})
            running = []
            bar.write(f"epoch {history[-1]['epoch']} ({phase}): train MSE to slow "
                      f"{history[-1]['train_mse_to_slow']:.5f}; val MSE to slow {v['mse_to_slow']:.5f}, to truth "
                      f"{v['mse_to_true']:.5f}; score Spearman {v['score_spearman']:.3f}, headroom "
                      f"{v['score_headroom']:.3f}")
            save_checkpoint()
    bar.close()
    train_s = time.perf_counter() - t_train
    if step < total:
        print(f"stopped at step {step} of {total}; continue with --resume", file=sys.stderr)
        return None

    if cfg.qat_epochs == 0:
        prepare_qat(model)  # observers only: calibrate them on training images before converting
        model.eval()
        with torch.inference_mode():
            for i in range(0, 2048, 256):
                model(torch.from_numpy(pre.normalize(x_train[i:i + 256])))
    int8 = convert_fast_tier(model)
    weights = out / "fast_tier_int8.pt"
    torch.save(int8.state_dict(), weights)
    v8 = _val_figures(_outputs(int8, val["x"], pre), val)
    record = {
        "config": asdict(cfg),
        "preprocess": pre.to_dict(),
        "teacher": {"weights": str(teacher_path), "preprocess": teacher_pre.to_dict()},
        "jitter": None if jitter is None else jitter.to_dict(),  # the ranges drawn, with p
        "history": history,
        "val_int8": v8,
        "data_s": data_s,
        "train_s": train_s,
        "train_images_per_s": cfg.batch_size * (step - start_step) / max(train_s, 1e-9),
        "size_mb": weights.stat().st_size / 1e6,
        "torch": torch.__version__,
    }
    (out / "training.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"fast tier (int8): val MSE to slow {v8['mse_to_slow']:.5f}, to truth {v8['mse_to_true']:.5f}; "
          f"score Spearman {v8['score_spearman']:.3f}, headroom {v8['score_headroom']:.3f}", file=sys.stderr)
    return record
