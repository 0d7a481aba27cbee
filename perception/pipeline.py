"""``edgecloud-train`` (``make models``): the whole training protocol in one resumable command.

Stages, each written to its own folder under ``--out`` and skipped when its result is already there (an
interrupted stage resumes from its checkpoint; run the same command again):

1. ``slow``: the full ResNet-18 (fp32, 90x160) on the train split (:mod:`perception.train`), or, with
   ``--slow-from ASSETS``, the slow model of an earlier run, its training record kept;
2. ``fast``: the fast tier, distilled from the slow model with its gap head, trained quantization-aware and
   converted to int8 (:mod:`perception.distill`);
3. ``assets``: both weights and the model card in ``OUT/assets``;
4. ``calibrate``: the selector's calibration on its own calibration-split images
   (:mod:`perception.selector_calibration`);
5. ``evaluate``: both tiers on the test split, per condition, and their latencies side by side.

``--scene`` names the renderer of every image the stages use (:mod:`perception.scenes`; ``xplane`` by
default), recorded in the run folder and the model card: a run resumes only with its own scene, and once
installed, the card's scene is what every synthetic frame is drawn with.

The model card records, for every stage, its configuration and measurements, and in ``data`` which images
each stage used (a test checks that the selector's calibration images touch no other stage's).
``edgecloud-perception install --from OUT/assets`` makes the result the shipped models.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import signal
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from perception.distill import DistillConfig
from perception.errors import DatasetError
from perception.fast_tier import GAMMA, VIEW_KINDS, view_kinds
from perception.scenes import SCENES
from perception.train import TrainConfig
from selector.help_format import HelpFormatter

if TYPE_CHECKING:
    from perception.finetune import FinetuneConfig

__all__ = ["STAGES", "data_roles", "main", "run"]

STAGES = ("slow", "fast", "assets", "calibrate", "evaluate")
SLOW_WEIGHTS_NAME = "resnet18_taxinet_fp32.pt"
FAST_WEIGHTS_NAME = "fast_tier_int8.pt"


def data_roles(slow: dict[str, Any], fast: DistillConfig, calibration: tuple[str, int, int],
               n_test: int, seed: int) -> list[dict[str, Any]]:
    """Which images each stage used: ``(split, start, n)`` per role, for the model card."""
    s = slow["config"]
    roles = [
        {"role": "slow.train", "split": "train", "start": 0, "n": s["n_train"], "seed": s["seed"],
         "used_for": "fitting the slow model"},
        {"role": "slow.val", "split": "calibration", "start": 0, "n": s["n_val"], "seed": s["seed"],
         "used_for": "the slow model's per-epoch validation MSE (reported; no selection, no early stopping)"},
        {"role": "slow.test", "split": "test", "start": 0, "n": s["n_test"], "seed": s["seed"],
         "used_for": "the slow model's test MSE after training (reported)"},
        {"role": "fast.train", "split": "train", "start": fast.train_start, "n": fast.n_train, "seed": fast.seed,
         "used_for": "distillation, the gap head, quantization-aware training and its observers"},
        {"role": "fast.val", "split": "calibration", "start": fast.val_start, "n": fast.n_val, "seed": fast.seed,
         "used_for": "the fast tier's per-epoch validation (reported; no epoch is selected, no early stopping) "
                     "and the adoption checks between trained tiers"},
        {"role": "selector.calibration", "split": calibration[0], "start": calibration[1], "n": calibration[2],
         "seed": seed, "used_for": "the selector's gap table, epsilon and M"},
        {"role": "evaluation.test", "split": "test", "start": 0, "n": n_test, "seed": seed,
         "used_for": "the figures of the model card (evaluate)"},
    ]
    return roles


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)


def slow_entry(record: dict[str, Any], weights: Path) -> dict[str, Any]:
    """The model card's entry of a slow model trained as ``record`` says, whose weights are ``weights`` (the
    entry that :func:`_slow_from` reads back)."""
    from perception.models import weights_identity

    return {"architecture": "resnet18", "weights": weights.name, "outputs": ["d", "theta"],
            "description": "torchvision resnet18(weights=None), fp32, 2-output regression head (d/10, theta/30)",
            "preprocess": record["preprocess"], "identity": weights_identity(weights), "training": record}


def _slow_from(assets: Path, dest: Path) -> dict[str, Any]:
    """Take the slow model and its training record from an assets folder (a model card of either layout)."""
    card = json.loads((assets / "model_card.json").read_text())
    if "models" in card:
        entry = card["models"]["slow"]
        weights, record = assets / entry["weights"], entry["training"]
    else:  # the layout before the fast tier had its own network: one preprocessing, one training record
        weights, record = assets / SLOW_WEIGHTS_NAME, card["training"]
    if not weights.is_file():
        raise FileNotFoundError(f"--slow-from: {weights} not found")
    _copy(weights, dest / SLOW_WEIGHTS_NAME)
    record = dict(record) | {"reused_from": str(assets)}
    (dest / "training.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


@contextmanager
def use_scene(out: Path, scene: str) -> Iterator[None]:
    """Draw every image of this process and its workers with ``scene`` while the block runs; refuse a run
    folder started with another."""
    from perception.scenes import scene_env

    if scene not in SCENES:
        raise ValueError(f"unknown scene {scene!r}; scenes: {', '.join(SCENES)}")
    marker = out / "scene"
    # a run folder from before scenes were recorded was drawn with the first one
    started = marker.read_text().strip() if marker.is_file() else (
        "taxinet-v1" if (out / "slow" / "training.json").is_file() else None)
    if started is not None and started != scene:
        raise ValueError(f"{out} was started with scene {started!r}, not {scene!r}: "
                         "use another --out or the same --scene")
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(scene + "\n")
    with scene_env(scene):
        yield


def run(out: Path, slow_cfg: TrainConfig, fast_cfg: DistillConfig, *, slow_from: Path | None = None,
        calibration: tuple[str, int, int] | None = None, n_test: int = 2000, seed: int = 0, threads: int = 2,
        stages: Sequence[str] = STAGES, quiet: bool = False, scene: str | None = None) -> dict[str, Any] | None:
    """Run (or resume) the protocol; returns the model card, or ``None`` if a stage stopped early. ``scene``
    (default: the environment's or the shipped one, :func:`perception.scenes.default_scene`) draws the images."""
    from perception.scenes import default_scene

    scene = scene or default_scene()
    with use_scene(out, scene):
        return _run(out, slow_cfg, fast_cfg, slow_from=slow_from, calibration=calibration, n_test=n_test,
                    seed=seed, threads=threads, stages=stages, quiet=quiet, scene=scene)


def _run(out: Path, slow_cfg: TrainConfig, fast_cfg: DistillConfig, *, slow_from: Path | None,
         calibration: tuple[str, int, int] | None, n_test: int, seed: int, threads: int,
         stages: Sequence[str], quiet: bool, scene: str) -> dict[str, Any] | None:
    import torch

    from perception.distill import distill
    from perception.models import weights_identity
    from perception.preprocess import Preprocessor
    from perception.selector_calibration import CALIBRATION_IMAGES
    from perception.train import train

    calibration = calibration or CALIBRATION_IMAGES
    torch.set_num_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, float] = {}
    slow_dir, fast_dir, assets = out / "slow", out / "fast", out / "assets"

    # 1. slow
    t = time.perf_counter()
    slow_record_path = slow_dir / "training.json"
    if not slow_record_path.is_file():
        if "slow" not in stages:
            raise FileNotFoundError(f"{slow_record_path} missing: run the slow stage first")
        if slow_from is not None:
            _slow_from(slow_from, slow_dir)
        else:
            rec = train(slow_cfg, resume=(slow_dir / "checkpoint.pt").is_file(), quiet=quiet,
                        workers=fast_cfg.workers)
            if rec is None:
                return None
    slow_record = json.loads(slow_record_path.read_text())
    times["slow"] = time.perf_counter() - t
    teacher_pre = Preprocessor.from_dict(slow_record["preprocess"])

    # 2. fast
    t = time.perf_counter()
    fast_record_path = fast_dir / "training.json"
    if "fast" in stages and not fast_record_path.is_file():
        rec = distill(fast_cfg, slow_dir / SLOW_WEIGHTS_NAME, teacher_pre,
                      resume=(fast_dir / "checkpoint.pt").is_file(), quiet=quiet)
        if rec is None:
            return None
    if not fast_record_path.is_file():
        return None
    fast_record = json.loads(fast_record_path.read_text())
    times["fast"] = time.perf_counter() - t

    # 3. assets: weights and the model card
    _copy(slow_dir / SLOW_WEIGHTS_NAME, assets / SLOW_WEIGHTS_NAME)
    _copy(fast_dir / FAST_WEIGHTS_NAME, assets / FAST_WEIGHTS_NAME)
    card_path = assets / "model_card.json"
    card: dict[str, Any] = json.loads(card_path.read_text()) if card_path.is_file() else {}
    card["models"] = {
        "slow": slow_entry(slow_record, assets / SLOW_WEIGHTS_NAME),
        "fast": {"architecture": "fast_tier", "weights": FAST_WEIGHTS_NAME, "hidden": fast_record["config"]["hidden"],
                 "views": list(view_kinds(fast_record["config"].get("views", 1))),
                 "outputs": ["d", "theta", "gap_head"],
                 "description": "ResNet-18 student (torchvision quantizable trunk, weights=None), int8 trunk "
                                "(QAT, x86 engine), float regression and gap heads",
                 "preprocess": fast_record["preprocess"], "identity": weights_identity(assets / FAST_WEIGHTS_NAME),
                 "training": fast_record},
    }
    fast_cfg_done = DistillConfig(**fast_record["config"])
    card["data"] = data_roles(slow_record, fast_cfg_done, calibration, n_test, seed)
    card["scene"] = scene
    from perception.distill import validate_fast_tier

    # the training record's figures are those of the code that trained it; these are the current code's
    card["models"]["fast"]["validation"] = validate_fast_tier(assets / FAST_WEIGHTS_NAME, fast_dir / "data_val.npz",
                                                              fast_cfg_done)
    card_path.write_text(json.dumps(card, indent=2, allow_nan=False) + "\n")

    from perception.predictor import Predictor

    fast = Predictor.load("fast", assets=assets, threads=threads)
    slow = Predictor.load("slow", assets=assets, threads=threads)

    # 4. calibrate
    t = time.perf_counter()
    cal_path = assets / "selector_calibration.json"
    if "calibrate" in stages:
        from perception.selector_calibration import calibrate_selector, card_entry

        cal, _ = calibrate_selector(fast, slow, images=calibration, seed=seed)
        cal.save(cal_path)
        card["selector_calibration"] = card_entry(cal, calibration, cal_path.name)
        if not quiet:
            print(cal.summary(), file=sys.stderr)
    times["calibrate"] = time.perf_counter() - t

    # 5. evaluate
    t = time.perf_counter()
    if "evaluate" in stages:
        from perception.cli import bench_models, evaluate_models

        card["evaluation"] = evaluate_models(assets, n_test, seed, threads)
        card["benchmark"] = bench_models(assets, threads, repeats=50)
    times["evaluate"] = time.perf_counter() - t
    card.setdefault("runs", []).append({"finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                                        "command": "edgecloud-train " + " ".join(sys.argv[1:]),
                                        "stages": list(stages), "seconds": times,
                                        "slow_reused_from": None if slow_from is None else str(slow_from)})
    card_path.write_text(json.dumps(card, indent=2, allow_nan=False) + "\n")
    return card


def build_parser() -> argparse.ArgumentParser:
    s, f = TrainConfig(), DistillConfig()
    p = argparse.ArgumentParser(prog="edgecloud-train", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--out", default="runs/models", help="folder of the run: slow/, fast/, assets/")
    p.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {', '.join(STAGES)}")
    p.add_argument("--slow-from", type=Path, default=None,
                   help="take the slow model from this assets folder instead of training it")
    p.add_argument("--seed", type=int, default=0, help="seed of data, initialization and order")
    p.add_argument("--scene", choices=SCENES, default="xplane",
                   help="the renderer of every image (perception.scenes); recorded in the run and the card")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--workers", type=int, default=f.workers,
                   help="processes rendering the training images (both models)")
    p.add_argument("--checkpoint-every", type=int, default=200, help="steps between checkpoints (both models)")
    p.add_argument("--n-test", type=int, default=2000, help="test images for the model card's evaluation")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    g = p.add_argument_group("slow model")
    g.add_argument("--slow-n-train", type=int, default=s.n_train, help="training images (train split)")
    g.add_argument("--slow-n-val", type=int, default=s.n_val, help="validation images (calibration split)")
    g.add_argument("--slow-epochs", type=int, default=s.epochs, help="passes over the training images")
    g.add_argument("--slow-batch-size", type=int, default=s.batch_size, help="images per step")
    g.add_argument("--slow-lr", type=float, default=s.lr, help="peak learning rate (AdamW, cosine)")
    g.add_argument("--slow-height", type=int, default=s.height, help="input height")
    g.add_argument("--slow-width", type=int, default=s.width, help="input width")
    g.add_argument("--slow-augment", type=float, default=s.augment, metavar="P",
                   help="probability that a training image is photometrically jittered (perception.augment); its "
                        "label is unchanged")
    g = p.add_argument_group("fast tier")
    g.add_argument("--fast-n-train", type=int, default=f.n_train, help="training images (train split)")
    g.add_argument("--fast-n-val", type=int, default=f.n_val, help="validation images (calibration split)")
    g.add_argument("--fast-epochs", type=int, default=f.epochs, help="float epochs")
    g.add_argument("--qat-epochs", type=int, default=f.qat_epochs, help="quantization-aware epochs after them")
    g.add_argument("--fast-batch-size", type=int, default=f.batch_size, help="images per step")
    g.add_argument("--fast-lr", type=float, default=f.lr, help="peak learning rate of the float phase")
    g.add_argument("--fast-height", type=int, default=f.height, help="input height")
    g.add_argument("--fast-width", type=int, default=f.width, help="input width")
    g.add_argument("--views", type=_views_arg, default=f.views, metavar="VIEWS",
                   help="the views of every frame, comma-separated, the frame first, from "
                        f"{', '.join(VIEW_KINDS)} (mirror: the mirror image; gamma, bright: copies with their "
                        f"pixels raised to {GAMMA} and to 1/{GAMMA}), all one batch through the trunk; the answer is "
                        "the views' mean and the gap head reads them all; 1 and 2 mean frame and frame,mirror")
    g.add_argument("--view-loss", choices=["answer", "each"], default=f.view_loss,
                   help="with several views, what is fitted to the slow model: the views' mean (answer) or every "
                        "view's answer (each: each view a model of the frame, their disagreement an ensemble's)")
    g.add_argument("--condition-weight", action="append", default=[], metavar="CONDITION=W",
                   help="weight of a condition's frames in the regression loss (repeatable; others weigh 1), "
                        "for example night=2")
    g.add_argument("--gap-loss", choices=["rank", "nll"], default=f.gap_loss, help="the gap head's loss")
    g.add_argument("--augment", type=float, default=f.augment, metavar="P",
                   help="probability that a training image is photometrically jittered (exposure, contrast, colour, "
                        "noise; perception.augment); its target stays the teacher's answer on the clean image")
    g.add_argument("--gap-weight", type=float, default=f.gap_weight,
                   help="weight of the gap head's loss on the trunk (0: the trunk ignores it)")
    g.add_argument("--fast-init-seed", type=int, default=None, metavar="SEED",
                   help="seed of the fast tier's initialization and batch order alone (default: --seed); its "
                        "images stay those of --seed, the same render as a run with that seed")
    from perception.finetune import FinetuneConfig

    ft = FinetuneConfig(folder="", base="")
    g = p.add_argument_group("fine-tuning on a folder (perception.finetune)")
    g.add_argument("--folder", default=None,
                   help="a labelled TaxiNet-format folder: after the stages above, fine-tune both tiers on it, "
                        "re-quantize and recalibrate; the result goes to OUT/finetune/assets")
    g.add_argument("--from-shipped", action="store_true",
                   help="with --folder: start from the installed models instead of running the stages above")
    g.add_argument("--ft-epochs", type=int, default=ft.epochs, help="passes over the folder's train part")
    g.add_argument("--ft-batch-size", type=int, default=ft.batch_size, help="images per step")
    g.add_argument("--ft-slow-lr", type=float, default=ft.slow_lr, help="peak learning rate of the slow model")
    g.add_argument("--ft-fast-lr", type=float, default=ft.fast_lr, help="peak learning rate of the fast tier")
    g.add_argument("--ft-replay", type=float, default=ft.replay,
                   help="generated frames mixed in per folder frame, against forgetting")
    g.add_argument("--ft-holdout", type=float, default=ft.holdout,
                   help="share of the folder held out: half for the selector's calibration, half for evaluation")
    g.add_argument("--ft-block", type=int, default=ft.block,
                   help="consecutive frames of an episode that stay together in one part of the split")
    g.add_argument("--ft-cal-min", type=int, default=ft.cal_min,
                   help="with fewer calibration frames than this, generated calibration images are added")
    g.add_argument("--ft-cal-synthetic", type=int, default=ft.cal_synthetic,
                   help="how many generated calibration images are then added")
    return p


def _views_arg(text: str) -> tuple[str, ...]:
    try:
        return view_kinds(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def parse_condition_weights(items: Sequence[str]) -> dict[str, float]:
    """``["night=2", ...]`` as ``{"night": 2.0}``; a malformed item or a condition named twice is an error."""
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        malformed = ValueError(f"--condition-weight {item!r}: expected CONDITION=W, for example night=2")
        try:
            weight = float(value)
        except ValueError:
            raise malformed from None
        if not sep or not name or math.isnan(weight):
            raise malformed
        if name in out:
            raise ValueError(f"--condition-weight: {name!r} is given twice")
        out[name] = weight
    return out


class Terminated(BaseException):
    """SIGTERM, raised where the run is, so that it unwinds as Ctrl-C does (render workers stopped)."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise Terminated


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        return _main(args)
    except (KeyboardInterrupt, Terminated) as exc:
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"edgecloud-train: {what}; the last checkpoint is kept: the same command resumes from it",
              file=sys.stderr)
        return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    try:
        stages = tuple(x.strip() for x in args.stages.split(",") if x.strip())
        bad = set(stages) - set(STAGES)
        if bad or not stages:
            raise ValueError(f"unknown stage(s) {sorted(bad)}; stages: {', '.join(STAGES)}")
        slow_cfg = TrainConfig(out=str(out / "slow"), n_train=args.slow_n_train, n_val=args.slow_n_val,
                               epochs=args.slow_epochs, batch_size=args.slow_batch_size, lr=args.slow_lr,
                               height=args.slow_height, width=args.slow_width, seed=args.seed, threads=args.threads,
                               checkpoint_every=args.checkpoint_every, augment=args.slow_augment)
        fast_cfg = DistillConfig(out=str(out / "fast"), n_train=args.fast_n_train, n_val=args.fast_n_val,
                                 epochs=args.fast_epochs, qat_epochs=args.qat_epochs,
                                 batch_size=args.fast_batch_size, lr=args.fast_lr, height=args.fast_height,
                                 width=args.fast_width, views=args.views, view_loss=args.view_loss,
                                 condition_weights=parse_condition_weights(args.condition_weight),
                                 gap_loss=args.gap_loss, gap_weight=args.gap_weight, augment=args.augment,
                                 seed=args.seed, init_seed=args.fast_init_seed, threads=args.threads,
                                 workers=args.workers,
                                 checkpoint_every=args.checkpoint_every)
        if args.slow_from is not None and not (args.slow_from / "model_card.json").is_file():
            raise FileNotFoundError(f"--slow-from: {args.slow_from}/model_card.json not found")
        if args.slow_from is not None:
            from perception.scenes import scene_of_card

            if scene_of_card(args.slow_from / "model_card.json") != args.scene:
                raise ValueError(f"--slow-from: {args.slow_from}'s slow model was trained on scene "
                                 f"{scene_of_card(args.slow_from / 'model_card.json')!r}, not {args.scene!r}")
        if args.n_test < 10 and not (args.n_test == 0 and args.from_shipped):
            raise ValueError("--n-test must be >= 10 (or 0 with --from-shipped: no synthetic test evaluation)")
        if args.from_shipped and not args.folder:
            raise ValueError("--from-shipped needs --folder (it names where fine-tuning starts)")
        if args.folder:
            from perception.dataset import read_folder

            read_folder(args.folder)  # a missing or malformed folder fails now, not after hours of training
        card = None
        if not args.from_shipped:
            card = run(out, slow_cfg, fast_cfg, slow_from=args.slow_from, n_test=args.n_test, seed=args.seed,
                       threads=args.threads, stages=stages, quiet=args.quiet, scene=args.scene)
            if card is None:
                print(f"stopped before the end (a stage was left out or stopped); run it again to continue ({out})",
                      file=sys.stderr)
                return 1
            ev = card.get("evaluation", {}).get("models", {})
            for kind in ("slow", "fast"):
                if kind in ev:
                    print(f"{kind}: test MSE (normalized) {ev[kind]['all']['mse_normalized']:.5f}")
            print(f"models, card and calibration in {out / 'assets'}; install with: edgecloud-perception install "
                  f"--from {out / 'assets'}")
        if args.folder:
            from perception.finetune import FinetuneConfig
            from perception.models import ASSETS

            base = ASSETS if args.from_shipped else out / "assets"
            ft_cfg = FinetuneConfig(folder=str(args.folder), base=str(base), out=str(out / "finetune"),
                                    holdout=args.ft_holdout, block=args.ft_block, epochs=args.ft_epochs,
                                    batch_size=args.ft_batch_size, slow_lr=args.ft_slow_lr,
                                    fast_lr=args.ft_fast_lr, replay=args.ft_replay, cal_min=args.ft_cal_min,
                                    cal_synthetic=args.ft_cal_synthetic, seed=args.seed, threads=args.threads)
            return _finetune(ft_cfg, n_test=args.n_test, workers=args.workers, quiet=args.quiet)
    except (ValueError, FileNotFoundError, DatasetError) as exc:
        print(f"edgecloud-train: error: {exc}", file=sys.stderr)
        return 2
    return 0


def _finetune(cfg: FinetuneConfig, *, n_test: int, workers: int, quiet: bool) -> int:
    from perception.cli import SIGN_MIN_D_M, print_folder
    from perception.finetune import finetune
    from perception.scenes import scene_of_card

    with use_scene(Path(cfg.out), scene_of_card(Path(cfg.base) / "model_card.json")):
        card = finetune(cfg, n_test=n_test, workers=workers, quiet=quiet)
    ft = card["finetune"]
    held = ft["heldout"]
    f, s = held["models"]["finetuned.fast"]["all"], held["models"]["finetuned.slow"]["all"]
    print(f"fine-tuned on {ft['frames']['train']} frames of {cfg.folder} (+{ft['replay_frames']} generated); "
          f"calibrated on {ft['frames']['calibration']}; evaluated on the {held['n']} held out below")
    print_folder({"folder": f"{cfg.folder} (evaluation part)", "n": held["n"], "sign_min_d_m": SIGN_MIN_D_M,
                   "d_sign_to_taxinet": 1.0, "models": held["models"],
                   "fast_vs_slow_rmse": {"d": f["rmse_d_m"] / s["rmse_d_m"] - 1,
                                         "theta": f["rmse_theta_deg"] / s["rmse_theta_deg"] - 1}})
    assets = Path(cfg.out) / "assets"
    print(f"models, card, calibration and split in {assets}; install with: edgecloud-perception install "
          f"--from {assets}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
