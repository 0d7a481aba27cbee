"""Fine-tuning both tiers on a user's labelled TaxiNet-format folder (``edgecloud-train --folder DIR``).

A roboticist with their own labelled frames (X-Plane captures of another airport, or real ones) adapts the
models the protocol trained (``OUT/assets``) or the installed ones (``--from-shipped``) to them:

1. **Split.** The folder's frames are grouped by episode (a TaxiNet file name is
   ``{airport}_{runway}_{period}_{weather}_{episode}_{index}``; the group is everything but the index) and
   by blocks of ``block`` consecutive indices inside an episode, since neighbouring frames are near-copies.
   Whole groups go to ``train``, to ``calibration`` (the selector's table) and to ``evaluation`` (reported,
   never used to choose anything); the split is written to ``split.json`` beside the models.
2. **Slow model.** The fp32 ResNet-18 continues training (AdamW, cosine schedule, a light photometric
   jitter) on the folder's train part, mixed with ``replay`` times as many generated frames of the scene it
   was trained on, so that it does not forget the conditions the folder lacks.
3. **Fast tier.** The int8 model is turned back into its quantization-aware float form
   (:func:`qat_from_int8`: the int8 weights, dequantized, and the int8 activation ranges as the observers'
   start), distilled from the fine-tuned slow model on the same frames with its gap head's loss, the
   observers following the new data for the first half of the epochs, then converted to int8 again.
4. **Calibration** of the selector on the calibration part (and, when it has fewer than ``cal_min`` frames,
   on generated calibration images too; the card says which), and **evaluation** of the base and fine-tuned
   models on the evaluation part, against a constant-zero prediction.

The folder's ``d`` is TaxiNet's (positive left of the centerline); the models answer in their scene's sign
(:data:`perception.scenes.TAXINET_D_SIGN`), and the labels are turned into it before training.
"""

from __future__ import annotations

import json
import re
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from perception.errors import DatasetError
from perception.fast_tier import FastTierNet, convert_fast_tier, load_fast_tier, prepare_qat
from perception.preprocess import Preprocessor
from perception.train import progress_bar, warmup_cosine

__all__ = ["FinetuneConfig", "finetune", "qat_from_int8", "split_groups"]

SLOW_WEIGHTS_NAME = "resnet18_taxinet_fp32.pt"
FAST_WEIGHTS_NAME = "fast_tier_int8.pt"
_INDEXED = re.compile(r"^(?P<group>.+?)_(?P<index>\d+)\.(?:png|jpe?g)$", re.IGNORECASE)


@dataclass(frozen=True)
class FinetuneConfig:
    folder: str
    base: str
    out: str = "runs/finetune"
    holdout: float = 0.3
    block: int = 25
    epochs: int = 5
    batch_size: int = 32
    slow_lr: float = 1e-5
    fast_lr: float = 2e-5
    weight_decay: float = 1e-4
    replay: float = 1.0
    jitter: float = 0.15
    cal_min: int = 500
    cal_synthetic: int = 2000
    seed: int = 0
    threads: int = 2

    def __post_init__(self) -> None:
        if not 0.0 < self.holdout < 1.0:
            raise ValueError("holdout must be in (0, 1)")
        for name in ("block", "epochs", "batch_size", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.replay < 0 or self.cal_min < 0 or self.cal_synthetic < 0 or not 0 <= self.jitter < 1:
            raise ValueError("replay, cal_min and cal_synthetic must be >= 0, and jitter in [0, 1)")
        if not (self.slow_lr > 0 and self.fast_lr > 0 and self.weight_decay >= 0):
            raise ValueError("learning rates must be > 0 and weight_decay >= 0")


# -- the int8 fast tier back in its quantization-aware form ------------------------------------------------

def _set_range(fq: Any, scale: float, zero_point: int) -> None:
    """Start a fake-quantize module (and its observer) at the int8 model's ``scale`` and ``zero_point``."""
    qmin, qmax = int(fq.quant_min), int(fq.quant_max)
    fq.scale.copy_(torch.tensor([scale]))
    fq.zero_point.copy_(torch.tensor([zero_point], dtype=fq.zero_point.dtype))
    obs = fq.activation_post_process
    obs.min_val = torch.tensor((qmin - zero_point) * scale)
    obs.max_val = torch.tensor((qmax - zero_point) * scale)


def _set_weight_range(fq: Any, w: torch.Tensor) -> None:
    """Start a per-channel symmetric weight fake-quantize at the int8 weights' own scales, so that the
    dequantized weights quantize back to themselves (an observer of the dequantized weights would find a
    largest magnitude of 127 steps where the original had up to 127.5, and shrink every layer a little)."""
    scales = w.q_per_channel_scales().to(torch.float32)
    half = (int(fq.quant_max) - int(fq.quant_min)) / 2
    fq.scale.resize_(scales.shape).copy_(scales)
    fq.zero_point.resize_(scales.shape).zero_()
    obs = fq.activation_post_process
    obs.min_val = -half * scales
    obs.max_val = half * scales


def qat_from_int8(int8: FastTierNet) -> FastTierNet:
    """The quantization-aware float twin of an int8 fast tier, ready to train and to convert again.

    Every fused conv(+bn)(+relu) gets the int8 weights dequantized, with its batch norm set to the identity
    (unit scale, the int8 bias as its shift) and frozen; every activation's fake quantization starts at the
    int8 scale and zero point. Converting the result without training gives the int8 model back (up to the
    rounding of a re-quantized weight)."""
    from torch.ao.nn.intrinsic import qat as nniqat

    from perception.models import quantization_warnings_filtered

    norm: dict[str, list[float]] = {}  # a photometric view's normalization, as the int8 tier holds it
    if int8.pixel_mean is not None and int8.pixel_std is not None:
        norm = {"mean": int8.pixel_mean.flatten().tolist(), "std": int8.pixel_std.flatten().tolist()}
    q = prepare_qat(FastTierNet(int8.hidden, int8.view_kinds, **norm))
    src = dict(int8.named_modules())
    with torch.no_grad(), quantization_warnings_filtered():
        for name, mod in q.named_modules():
            if isinstance(mod, nniqat.ConvBn2d | nniqat.ConvBnReLU2d):
                s = src[name]
                mod.weight.copy_(s.weight().dequantize())
                bn = mod.bn
                bn.weight.fill_(1.0)
                bn.bias.copy_(s.bias().detach())
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0 - bn.eps)
                mod.freeze_bn_stats()
                _set_weight_range(mod.weight_fake_quant, s.weight())
                _set_range(mod.activation_post_process, float(s.scale), int(s.zero_point))
            elif name == "quant" or name.endswith("add_relu"):
                s = src[name]
                _set_range(mod.activation_post_process, float(s.scale), int(s.zero_point))
        for head in ("head", "gap_head"):
            getattr(q, head).load_state_dict(getattr(int8, head).state_dict())
    return q


# -- the folder and its split --------------------------------------------------------------------------------

def split_groups(filenames: tuple[str, ...] | list[str], *, holdout: float, block: int,
                 seed: int) -> NDArray[np.str_]:
    """``"train"``, ``"calibration"`` or ``"evaluation"`` per frame, whole groups at a time.

    A group is a file name's episode (all but its trailing index) and a block of ``block`` consecutive
    indices; names without a trailing index are blocks of ``block`` frames in file order. About ``holdout``
    of the frames are held out, half for calibration and half for evaluation (at least one group each)."""
    keys = []
    for k, name in enumerate(filenames):
        m = _INDEXED.match(Path(name).name)
        keys.append(f"{m['group']}#{int(m['index']) // block}" if m else f"#{k // block}")
    groups = sorted(set(keys))
    if len(groups) < 3:
        raise DatasetError(f"the folder's {len(filenames)} frames make {len(groups)} group(s) of {block}: "
                           "at least 3 are needed (train, calibration, evaluation); use a smaller block")
    order = np.random.default_rng(seed).permutation(len(groups))
    size = {g: 0 for g in groups}
    for key in keys:
        size[key] += 1
    role: dict[str, str] = {}
    held = {"calibration": 0, "evaluation": 0}
    target = holdout * len(filenames) / 2
    for i in order:
        g = groups[i]
        want = [r for r, n in held.items() if n == 0 or n < target]
        if want and len(role) < len(groups) - 1:
            r = min(want, key=lambda r: held[r])
            role[g] = r
            held[r] += size[g]
        else:
            role[g] = "train"
    return np.array([role[k] for k in keys])


@dataclass
class _Frames:
    slow: NDArray[np.uint8]
    fast: NDArray[np.uint8]
    targets: NDArray[np.float32]  # normalized, in the models' sign of d
    condition: NDArray[np.str_]


def _read_frames(folder: Path, pres: tuple[Preprocessor, Preprocessor], d_sign: float,
                 quiet: bool) -> tuple[_Frames, Any]:
    from perception.dataset import read_folder
    from perception.errors import PerceptionError
    from perception.preprocess import decode_image

    tf = read_folder(folder)
    if len(tf) < 10:
        raise DatasetError(f"{folder}/labels.csv lists {len(tf)} frames: fine-tuning needs at least 10")
    slow, fast = [], []
    bar = progress_bar(total=len(tf), desc="read folder", unit="img", quiet=quiet)
    for k in range(len(tf)):
        try:
            img = decode_image(tf.read_bytes(k))
        except (OSError, PerceptionError) as exc:
            raise DatasetError(f"{folder / tf.filenames[k]}: {exc}") from None
        slow.append(pres[0].resize(img))
        fast.append(pres[1].resize(img))
        bar.update(1)
    bar.close()
    t = tf.targets.copy()
    t[:, 0] *= d_sign
    return _Frames(np.stack(slow), np.stack(fast), t, np.asarray(tf.conditions)), tf


def _replay(n: int, pres: tuple[Preprocessor, Preprocessor], seed: int, workers: int, quiet: bool) -> _Frames:
    """``n`` generated train-split frames (the base model's own kind), at both models' sizes."""
    from perception.dataset import _CHUNK, render_chunks, render_resized

    sizes = ((pres[0].height, pres[0].width), (pres[1].height, pres[1].width))
    parts = []
    bar = progress_bar(total=n, desc="render replay", unit="img", quiet=quiet)
    jobs = [("train", k, min(_CHUNK, n - k), seed, sizes) for k in range(0, n, _CHUNK)]
    with render_chunks(render_resized, jobs, workers) as results:
        for part in results:
            parts.append(part)
            bar.update(len(part[1]))
    bar.close()
    if not parts:
        return _Frames(np.zeros((0, *sizes[0], 3), np.uint8), np.zeros((0, *sizes[1], 3), np.uint8),
                       np.zeros((0, 2), np.float32), np.zeros(0, dtype="<U9"))
    return _Frames(np.concatenate([p[0][0] for p in parts]), np.concatenate([p[0][1] for p in parts]),
                   np.concatenate([p[1] for p in parts]).astype(np.float32),
                   np.concatenate([p[2] for p in parts]))


def _jitter(x: NDArray[np.uint8], rng: np.random.Generator, amount: float) -> NDArray[np.uint8]:
    """Per-image brightness and contrast within ``1 +- amount``: captures differ in exposure."""
    if amount == 0:
        return x
    n = len(x)
    b = rng.uniform(1 - amount, 1 + amount, size=(n, 1, 1, 1))
    c = rng.uniform(1 - amount, 1 + amount, size=(n, 1, 1, 1))
    f = x.astype(np.float32)
    mean = f.mean(axis=(1, 2, 3), keepdims=True)
    return np.clip((f - mean) * c + mean * b, 0, 255).astype(np.uint8)


def _folder_figures(y: NDArray[Any], t: NDArray[Any], cond: NDArray[np.str_]) -> dict[str, dict[str, float]]:
    """RMSE (m, deg), normalized MSE and sign agreement, overall and per condition (normalized inputs)."""
    from perception.cli import folder_errors
    from perception.runway import D_NORM, THETA_NORM

    groups = {"all": np.ones(len(t), dtype=bool)} | {c: cond == c for c in sorted(set(cond.tolist()))}
    return {g: folder_errors(y[m, 0] * D_NORM, y[m, 1] * THETA_NORM, t[m, 0] * D_NORM, t[m, 1] * THETA_NORM)
            for g, m in groups.items()}


# -- the two stages ------------------------------------------------------------------------------------------

def _finetune_slow(cfg: FinetuneConfig, base_weights: Path, pre: Preprocessor, x: NDArray[np.uint8],
                   y: NDArray[np.float32], out: Path, quiet: bool) -> tuple[nn.Module, list[dict[str, Any]]]:
    from perception.models import load_slow

    model = load_slow(base_weights)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.slow_lr, weight_decay=cfg.weight_decay)
    steps = max(1, len(x) // cfg.batch_size)
    total = steps * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, total, max(1, min(50, total // 10))))
    history: list[dict[str, Any]] = []
    bar = progress_bar(total=total, desc="fine-tune slow", unit="step", quiet=quiet)
    loss_fn = nn.MSELoss()
    for epoch in range(cfg.epochs):
        rng = np.random.default_rng([cfg.seed, 1, epoch])
        order = rng.permutation(len(x))
        model.train()
        # the batch norms keep the statistics of the base's training set: a user's folder is too small (and
        # its batches too unlike the whole) for new running statistics to be better ones
        for m in model.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        running = []
        for b in range(steps):
            idx = np.sort(order[b * cfg.batch_size:(b + 1) * cfg.batch_size])
            xb = torch.from_numpy(pre.normalize(_jitter(x[idx], rng, cfg.jitter)))
            loss = loss_fn(model(xb), torch.from_numpy(y[idx]))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            running.append(loss.item())
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{np.mean(running[-20:]):.4f}", refresh=False)
        history.append({"epoch": epoch + 1, "train_mse": float(np.mean(running))})
    bar.close()
    model.eval()
    torch.save(model.state_dict(), out / SLOW_WEIGHTS_NAME)
    return model, history


def _finetune_fast(cfg: FinetuneConfig, base_weights: Path, fast_card: dict[str, Any], pre: Preprocessor,
                   x: NDArray[np.uint8], y_slow: NDArray[np.float32], out: Path,
                   quiet: bool) -> list[dict[str, Any]]:
    from perception.distill import gap_loss_fn, regression_loss
    from perception.models import quantization_warnings_filtered

    tc = fast_card.get("training", {}).get("config", {})
    gap_loss, gap_weight = str(tc.get("gap_loss", "rank")), float(tc.get("gap_weight", 0.01))
    margin = float(tc.get("rank_margin", 0.25))
    view_loss = str(tc.get("view_loss", "answer"))  # the tier's own training: its views keep their roles
    model = qat_from_int8(load_fast_tier(base_weights, hidden=int(fast_card.get("hidden", 128)),
                                         views=fast_card.get("views", 1)))
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.fast_lr,
                            weight_decay=cfg.weight_decay)
    steps = max(1, len(x) // cfg.batch_size)
    total = steps * cfg.epochs
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, total, max(1, min(50, total // 10))))
    freeze_at = total // 2
    history: list[dict[str, Any]] = []
    bar = progress_bar(total=total, desc="fine-tune fast", unit="step", quiet=quiet)
    step = 0
    target = torch.from_numpy(y_slow)
    for epoch in range(cfg.epochs):
        rng = np.random.default_rng([cfg.seed, 2, epoch])
        order = rng.permutation(len(x))
        model.train()  # the batch norms stay frozen (qat_from_int8); the observers follow until freeze_at
        running = []
        for b in range(steps):
            if step == freeze_at:
                model.apply(torch.ao.quantization.disable_observer)
            idx = np.sort(order[b * cfg.batch_size:(b + 1) * cfg.batch_size])
            xb = torch.from_numpy(pre.normalize(_jitter(x[idx], rng, cfg.jitter)))
            with quantization_warnings_filtered():
                err, reg, s = regression_loss(model, xb, target[idx], view_loss, detach_gap=gap_weight == 0)
            gap = gap_loss_fn(gap_loss, s, err.detach(), margin)
            loss = reg + gap_weight * gap if gap_weight > 0 else reg + gap
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            running.append((reg.item(), gap.item()))
            bar.update(1)
        history.append({"epoch": epoch + 1, "train_mse_to_slow": float(np.mean([r[0] for r in running])),
                        "train_gap_loss": float(np.mean([r[1] for r in running]))})
    bar.close()
    int8 = convert_fast_tier(model)
    torch.save(int8.state_dict(), out / FAST_WEIGHTS_NAME)
    return history


def _outputs(pred: Any, x: NDArray[np.uint8], batch: int = 64) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A predictor's served outputs (normalized, clipped to the label box) and its gap score on frames of its
    own size."""
    ys, ss = [], []
    for i in range(0, len(x), batch):
        y, scores = pred.outputs(pred.preprocessor.batch(x[i:i + batch]))
        ys.append(y)
        ss.append(scores.get("gap_head", np.zeros(len(y))))
    return np.concatenate(ys), np.concatenate(ss)


def finetune(cfg: FinetuneConfig, *, n_test: int = 2000, workers: int = 2,
             quiet: bool = False) -> dict[str, Any]:
    """Fine-tune, quantize, calibrate and evaluate; the models, card, calibration and split in ``OUT/assets``.

    Returns the model card."""
    from perception.models import weights_identity
    from perception.predictor import Predictor
    from perception.scenes import TAXINET_D_SIGN, scene_of_card
    from perception.selector_calibration import calibrate_on_pairs, paired_outputs

    torch.set_num_threads(cfg.threads)
    base, out = Path(cfg.base), Path(cfg.out)
    card_path = base / "model_card.json"
    if not card_path.is_file():
        raise FileNotFoundError(f"{card_path} not found: the base models must come with their model card")
    card: dict[str, Any] = json.loads(card_path.read_text())
    if "models" not in card or card["models"].get("fast", {}).get("architecture") != "fast_tier":
        raise ValueError(f"{card_path}: fine-tuning needs a fast tier of its own network (architecture fast_tier)")
    scene = scene_of_card(card_path)
    d_sign = TAXINET_D_SIGN.get(scene, 1.0)
    slow_pre = Preprocessor.from_dict(card["models"]["slow"]["preprocess"])
    fast_pre = Preprocessor.from_dict(card["models"]["fast"]["preprocess"])
    pres = (slow_pre, fast_pre)
    assets = out / "assets"
    work = out / "work"
    assets.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}

    t0 = time.perf_counter()
    frames, tf = _read_frames(Path(cfg.folder), pres, d_sign, quiet)
    role = split_groups(tf.filenames, holdout=cfg.holdout, block=cfg.block, seed=cfg.seed)
    parts = {r: np.flatnonzero(role == r) for r in ("train", "calibration", "evaluation")}
    (assets / "split.json").write_text(json.dumps(
        {"folder": str(cfg.folder), "block": cfg.block, "seed": cfg.seed,
         **{r: [tf.filenames[i] for i in idx] for r, idx in parts.items()}}, indent=1) + "\n")
    n_replay = int(round(cfg.replay * len(parts["train"])))
    rep = _replay(n_replay, pres, cfg.seed, workers, quiet)
    tr = parts["train"]
    x_slow = np.concatenate([frames.slow[tr], rep.slow])
    x_fast = np.concatenate([frames.fast[tr], rep.fast])
    y = np.concatenate([frames.targets[tr], rep.targets])
    times["data"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    slow_model, slow_hist = _finetune_slow(cfg, base / card["models"]["slow"]["weights"], slow_pre, x_slow, y,
                                           work, quiet)
    from perception.models import predict_numpy

    y_teacher = predict_numpy(slow_model, slow_pre.normalize(x_slow), batch_size=64).astype(np.float32)
    times["slow"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    fast_hist = _finetune_fast(cfg, base / card["models"]["fast"]["weights"], card["models"]["fast"], fast_pre,
                               x_fast, y_teacher, work, quiet)
    times["fast"] = time.perf_counter() - t0
    for name in (SLOW_WEIGHTS_NAME, FAST_WEIGHTS_NAME):
        shutil.copyfile(work / name, assets / name)

    new = json.loads(json.dumps(card))
    new["models"]["slow"]["weights"] = SLOW_WEIGHTS_NAME
    new["models"]["fast"]["weights"] = FAST_WEIGHTS_NAME
    new["models"]["slow"]["identity"] = weights_identity(assets / SLOW_WEIGHTS_NAME)
    new["models"]["fast"]["identity"] = weights_identity(assets / FAST_WEIGHTS_NAME)
    new["models"]["fast"].pop("validation", None)  # figures of the base weights
    (assets / "model_card.json").write_text(json.dumps(new, indent=2, allow_nan=False) + "\n")

    # calibration: the folder's calibration part, with generated calibration images when it is small
    t0 = time.perf_counter()
    fast = Predictor.load("fast", assets=assets, threads=cfg.threads)
    slow = Predictor.load("slow", assets=assets, threads=cfg.threads)
    cal = parts["calibration"]
    yf, sf = _outputs(fast, frames.fast[cal])
    ys, _ = _outputs(slow, frames.slow[cal])
    pairs: dict[str, NDArray[Any]] = {"y_fast": yf, "y_slow": ys, "y_true": frames.targets[cal].astype(np.float64),
                                      "condition": frames.condition[cal], "score:gap_head": sf}
    sources = [{"images": "folder", "folder": str(cfg.folder), "n": int(len(cal))}]
    if len(cal) < cfg.cal_min and cfg.cal_synthetic > 0:
        from perception.selector_calibration import CALIBRATION_IMAGES

        split, start, _ = CALIBRATION_IMAGES
        syn = paired_outputs(fast, slow, split, start, cfg.cal_synthetic, seed=cfg.seed)
        pairs = {k: np.concatenate([pairs[k], syn[k]]) for k in pairs}
        sources.append({"images": "generated", "split": split, "start": start, "n": cfg.cal_synthetic,
                        "scene": scene})
    calibration = calibrate_on_pairs(pairs, fast, slow, metadata={"sources": sources, "finetuned_on": cfg.folder})
    calibration.save(assets / "selector_calibration.json")
    times["calibrate"] = time.perf_counter() - t0

    # evaluation: the base and the fine-tuned tiers on the held-out evaluation part
    t0 = time.perf_counter()
    ev = parts["evaluation"]
    t_ev, c_ev = frames.targets[ev], frames.condition[ev]
    held: dict[str, Any] = {"n": int(len(ev)), "models": {}}
    for label, where in (("base", base), ("finetuned", assets)):
        for kind in ("slow", "fast"):
            p = Predictor.load(kind, assets=where, threads=cfg.threads)  # type: ignore[arg-type]
            yk, _ = _outputs(p, (frames.slow if kind == "slow" else frames.fast)[ev])
            held["models"][f"{label}.{kind}"] = _folder_figures(yk, t_ev, c_ev)
    held["models"]["zero"] = _folder_figures(np.zeros_like(t_ev), t_ev, c_ev)
    new["finetune"] = {
        "config": asdict(cfg), "base": str(base), "base_identities": {k: card["models"][k].get("identity")
                                                                       for k in ("slow", "fast")},
        "frames": {r: int(len(idx)) for r, idx in parts.items()}, "replay_frames": n_replay,
        "d_sign_from_taxinet": d_sign, "slow_history": slow_hist, "fast_history": fast_hist,
        "heldout": held, "split_file": "split.json",
    }
    new["selector_calibration"] = {"file": "selector_calibration.json", "sources": sources,
                                   "feature": calibration.table.feature if calibration.table else None,
                                   "source": calibration.table.source if calibration.table else None}
    new["data"] = [*card.get("data", []), *[
        {"role": f"finetune.{r}", "folder": str(cfg.folder), "n": int(len(idx)), "seed": cfg.seed,
         "used_for": {"train": "fine-tuning both tiers (with generated replay frames)",
                      "calibration": "the selector's gap table, epsilon and M",
                      "evaluation": "the held-out figures of the fine-tune (reported; no selection)"}[r]}
        for r, idx in parts.items()]]
    if n_test > 0:
        from perception.cli import evaluate_models

        new["evaluation"] = evaluate_models(assets, n_test, cfg.seed, cfg.threads)
    times["evaluate"] = time.perf_counter() - t0
    new.setdefault("runs", []).append({"finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                       "command": "edgecloud-train " + " ".join(sys.argv[1:]),
                                       "stages": ["finetune"], "seconds": times})
    (assets / "model_card.json").write_text(json.dumps(new, indent=2, allow_nan=False) + "\n")
    return new
