"""``edgecloud-perception``: the runway data, the two models and their measurements.

    edgecloud-perception generate --split test --n 200 --out data/test        # PNGs + TaxiNet labels.csv
    edgecloud-perception generate --sequence --frames 300 --out data/run      # a taxiing run, frame by frame
    edgecloud-perception install --from runs/models/assets                    # a training run -> shipped
    edgecloud-perception evaluate --n 2000                                    # MSE / RMSE, per condition
    edgecloud-perception evaluate --folder ../xplane_taxinet_val              # any TaxiNet-format folder
    edgecloud-perception bench                                                # fast vs slow latency
    edgecloud-perception calibrate                                            # the selector's calibration
    edgecloud-perception gap-analysis --n 4000                                # can a score rank the gap?
    edgecloud-perception robustness --n 400                                   # errors under camera shifts
    edgecloud-perception side-by-side --folder DIR --scene xplane             # real frames beside renders

Every command prints a table and, with ``--json FILE``, writes its figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from perception.engines import ENGINES, QUANT_ENGINE, quant_engine
from perception.errors import PerceptionError
from perception.scenes import SCENES
from selector.help_format import HelpFormatter

ASSETS_HELP = "folder of the shipped models (default: the package's assets)"


def _assets(path: str | None) -> Path:
    from perception.models import ASSETS

    return Path(path) if path else ASSETS


def _write_json(data: Any, path: str | None) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
        print(f"wrote {path}")


def _update_card(assets: Path, key: str, value: Any) -> None:
    card = assets / "model_card.json"
    data = json.loads(card.read_text()) if card.is_file() else {}
    data[key] = value
    card.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")


# -- generate ---------------------------------------------------------------------------------------

def cmd_generate(args: argparse.Namespace) -> int:
    from perception.dataset import generate, write_folder
    from perception.scenes import make_renderer

    r = make_renderer(args.scene)
    t0 = time.perf_counter()
    if args.sequence:
        poses, times = r.trajectory(np.random.default_rng(args.seed), args.frames, fps=args.fps, speed=args.speed,
                                    s0=args.s0, condition=args.condition, occluder=not args.no_occluder)
        images = r.render(poses, np.random.default_rng([args.seed, 1]))
        path = write_folder(args.out, images, poses, d_sign=r.D_SIGN, times=times, prefix="run")
    else:
        images, poses = generate(args.split, args.n, seed=args.seed, renderer=r)
        path = write_folder(args.out, images, poses, d_sign=r.D_SIGN, prefix=args.split)
    dt = time.perf_counter() - t0
    print(f"wrote {len(poses)} images and {path} in {dt:.1f} s")
    return 0


# -- install -----------------------------------------------------------------------------------------------

def cmd_install(args: argparse.Namespace) -> int:
    """Copy a training run's assets (the weights its model card names, the card, the calibration) into place."""
    src = Path(args.source)
    card_path = src / "model_card.json"
    if not card_path.is_file():
        raise PerceptionError(f"{card_path} not found: run edgecloud-train first (it writes OUT/assets)")
    card = json.loads(card_path.read_text())
    if "models" not in card:
        raise PerceptionError(f"{card_path} has no 'models' section")
    files = [str(m["weights"]) for m in card["models"].values()] + ["model_card.json"]
    if (src / "selector_calibration.json").is_file():
        files.append("selector_calibration.json")
    for name in files:
        if not (src / name).is_file():
            raise PerceptionError(f"{src / name} not found")
    assets = _assets(args.assets)
    assets.mkdir(parents=True, exist_ok=True)
    for name in files:
        shutil.copyfile(src / name, assets / (name + ".tmp"))
        (assets / (name + ".tmp")).replace(assets / name)
    stale = [p for p in assets.glob("*.pt") if p.name not in files]
    for p in stale:
        p.unlink()
    print(f"installed {', '.join(files)} into {assets}" + (f"; removed {', '.join(p.name for p in stale)}"
                                                           if stale else ""))
    return 0


# -- evaluate -----------------------------------------------------------------------------------------

def _errors(y: np.ndarray, y_true: np.ndarray, cond: np.ndarray) -> dict[str, dict[str, float]]:
    from perception.runway import rmse_m_deg

    rows = {"all": np.ones(len(y), dtype=bool)} | {c: cond == c for c in sorted(set(cond.tolist()))}
    per = {}
    for name, m in rows.items():
        rmse_d, rmse_theta = rmse_m_deg(y[m], y_true[m])
        per[name] = {"n": int(m.sum()), "mse_normalized": float(np.mean(np.square(y[m] - y_true[m]).sum(axis=1))),
                     "rmse_d_m": rmse_d, "rmse_theta_deg": rmse_theta}
    return per


def evaluate_models(assets: Path, n: int, seed: int, threads: int, engine: str = "auto") -> dict[str, Any]:
    """Both tiers on the first ``n`` test images: MSE (normalized), RMSE in m and deg, per condition; the fast
    tier under the quantized engine ``engine``."""
    from perception.predictor import Predictor
    from perception.selector_calibration import paired_outputs

    fast = Predictor.load("fast", assets=assets, threads=threads, engine=engine)
    slow = Predictor.load("slow", assets=assets, threads=threads)
    pairs = paired_outputs(fast, slow, "test", 0, n, seed=seed)
    y_true, cond = pairs["y_true"], np.asarray(pairs["condition"]).astype(str)
    out: dict[str, Any] = {"n": n, "split": "test", "seed": seed, "fast_engine": fast.engine, "models": {
        "slow": _errors(pairs["y_slow"], y_true, cond), "fast": _errors(pairs["y_fast"], y_true, cond)}}
    trivial = y_true - y_true.mean(axis=0)
    out["trivial_mse_normalized"] = float(np.mean(np.square(trivial).sum(axis=1)))
    s, f = out["models"]["slow"]["all"]["mse_normalized"], out["models"]["fast"]["all"]["mse_normalized"]
    out["fast_loss_increase"] = (f - s) / s
    out["mean_loss_gap"] = float(np.mean(np.square(pairs["y_fast"] - pairs["y_slow"]).sum(axis=1)))
    return out


#: Cross-track errors smaller than this are too close to the line for their sign to count.
SIGN_MIN_D_M = 0.5


def folder_errors(d: np.ndarray, th: np.ndarray, d_true: np.ndarray, th_true: np.ndarray) -> dict[str, float]:
    """RMSE (m, deg), normalized MSE and the sign agreement of ``d`` (where ``|d_true| > SIGN_MIN_D_M``)."""
    from perception.runway import D_NORM, THETA_NORM

    big = np.abs(d_true) > SIGN_MIN_D_M
    return {"n": int(len(d)), "rmse_d_m": float(np.sqrt(np.mean(np.square(d - d_true)))),
            "rmse_theta_deg": float(np.sqrt(np.mean(np.square(th - th_true)))),
            "mse_normalized": float(np.mean(np.square((d - d_true) / D_NORM) + np.square((th - th_true) / THETA_NORM))),
            "sign_right": int((np.sign(d[big]) == np.sign(d_true[big])).sum()), "sign_frames": int(big.sum())}


def evaluate_folder(folder: Path, assets: Path, threads: int, batch: int = 16, engine: str = "auto") -> dict[str, Any]:
    """Both tiers on every frame of a TaxiNet-format folder (ours or the NASA ULI dataset's), against a
    constant-zero prediction, overall and per condition (from the folder's period_of_day and cloud_type); the
    fast tier under the quantized engine ``engine``."""
    from perception.dataset import read_folder
    from perception.predictor import Predictor
    from perception.scenes import TAXINET_D_SIGN, scene_of_card

    tf = read_folder(folder)
    scene = scene_of_card(assets / "model_card.json")
    sign = TAXINET_D_SIGN.get(scene, 1.0)  # the models answer in their scene's sign of d; TaxiNet's is left
    if len(tf) == 0:
        raise PerceptionError(f"{folder}/labels.csv lists no frames")
    preds: dict[str, list[tuple[float, float]]] = {"slow": [], "fast": []}
    kinds: tuple[Literal["slow", "fast"], ...] = ("slow", "fast")
    fast_engine: str | None = None
    for kind in kinds:
        model = Predictor.load(kind, assets=assets, threads=threads, engine=engine)
        if kind == "fast":
            fast_engine = model.engine
        for k0 in range(0, len(tf), batch):
            images = [tf.read_image(k) for k in range(k0, min(k0 + batch, len(tf)))]
            preds[kind] += [(sign * p.d_m, p.theta_deg) for p in model.predict(images)]
    cond = np.asarray(tf.conditions)
    groups = {"all": np.ones(len(tf), dtype=bool)} | {c: cond == c for c in sorted(set(cond.tolist()))}
    out: dict[str, Any] = {"folder": str(folder), "n": len(tf), "sign_min_d_m": SIGN_MIN_D_M, "models": {}}
    out["scene"], out["d_sign_to_taxinet"] = scene, sign
    out["fast_engine"] = fast_engine
    for name, rows in [*preds.items(), ("zero", [(0.0, 0.0)] * len(tf))]:
        y = np.asarray(rows, dtype=float)
        out["models"][name] = {g: folder_errors(y[m, 0], y[m, 1], tf.d[m], tf.theta[m]) for g, m in groups.items()}
    s, f = out["models"]["slow"]["all"], out["models"]["fast"]["all"]
    out["fast_vs_slow_rmse"] = {"d": f["rmse_d_m"] / s["rmse_d_m"] - 1,
                                "theta": f["rmse_theta_deg"] / s["rmse_theta_deg"] - 1}
    return out


def print_folder(res: dict[str, Any]) -> None:
    """The table of :func:`evaluate_folder`'s result (or one of that shape): per model and condition."""
    print(f"{res['folder']}: {res['n']} labelled frames; sign of d counted where |d| > {res['sign_min_d_m']} m")
    if res["d_sign_to_taxinet"] != 1.0:
        print(f"the models were trained on scene {res['scene']}, whose d is positive right of the centerline: "
              "their d is read with the opposite sign, TaxiNet's (positive left)")
    w = max(6, *(len(k) for k in res["models"]))
    print(f"{'model':<{w}} {'condition':<10} {'n':>4} {'RMSE d (m)':>11} {'RMSE theta (deg)':>17} "
          f"{'MSE (norm.)':>12} {'sign of d right':>16}")
    for kind, per in res["models"].items():
        for cond, r in per.items():
            sign = f"{r['sign_right']}/{r['sign_frames']}" if r["sign_frames"] else "-"
            print(f"{kind:<{w}} {cond:<10} {r['n']:>4} {r['rmse_d_m']:>11.3f} {r['rmse_theta_deg']:>17.3f} "
                  f"{r['mse_normalized']:>12.5f} {sign:>16}")
    v = res["fast_vs_slow_rmse"]
    print(f"fast tier's RMSE vs the slow model's: d {100 * v['d']:+.1f}%, theta {100 * v['theta']:+.1f}% "
          "('zero' predicts d = 0, theta = 0 on every frame)")


def _engine_line(engine: str | None) -> str:
    note = ("" if engine == QUANT_ENGINE
            else f" (the model card's figures and the selector's table are {QUANT_ENGINE}'s)")
    return f"the fast tier runs with the {engine} quantized engine{note}"


def cmd_evaluate(args: argparse.Namespace) -> int:
    engine = quant_engine(args.engine)
    if args.record and args.folder:
        raise PerceptionError("--record stores the test split's figures; it does not apply to --folder")
    if args.record and engine != QUANT_ENGINE:
        raise PerceptionError(f"--record: the model card holds the {QUANT_ENGINE} engine's figures, and the fast tier "
                              f"would run with {engine} (leave --record out; --json keeps the figures)")
    if args.folder:
        res = evaluate_folder(Path(args.folder), _assets(args.assets), args.threads, engine=engine)
        print_folder(res)
        print(_engine_line(res["fast_engine"]))
        _write_json(res, args.json)
        return 0
    res = evaluate_models(_assets(args.assets), args.n, args.seed, args.threads, engine=engine)
    print(f"test split, first {res['n']} images (predicting the mean: MSE {res['trivial_mse_normalized']:.4f}); "
          + _engine_line(res["fast_engine"]))
    print(f"{'model':<6} {'condition':<10} {'n':>6} {'MSE (norm.)':>12} {'RMSE d (m)':>11} {'RMSE theta (deg)':>17}")
    for kind, per in res["models"].items():
        for cond, r in per.items():
            print(f"{kind:<6} {cond:<10} {r['n']:>6} {r['mse_normalized']:>12.5f} {r['rmse_d_m']:>11.3f} "
                  f"{r['rmse_theta_deg']:>17.3f}")
    print(f"fast tier's loss vs the slow model's: {100 * res['fast_loss_increase']:+.1f}%  (paper: +64%); "
          f"mean loss gap L(y_fast, y_slow) {res['mean_loss_gap']:.2e}")
    _write_json(res, args.json)
    if args.record:
        _update_card(_assets(args.assets), "evaluation", res)
    return 0


# -- bench -------------------------------------------------------------------------------------------------

def bench_models(assets: Path, threads: int, repeats: int, seed: int = 0,
                 engines: Sequence[str] = ("auto",)) -> dict[str, Any]:
    """The two tiers side by side in one process with the same threads: batch-1 latency of the model (every
    head included; the fast tier with all its views as one batch, a one-view tier also with a mirror pass), batch-8
    throughput. The fast tier runs under each quantized engine of ``engines`` (the first is ``fast``, the
    others ``fast@ENGINE``, each with its answers' largest difference from the first's on the same frames)."""
    import torch

    from perception.dataset import generate
    from perception.predictor import Predictor
    from perception.runway import D_NORM, THETA_NORM

    names = list(dict.fromkeys(quant_engine(e) for e in engines))  # each engine once, "auto" resolved
    if not names:
        raise ValueError("no quantized engine to bench")
    torch.set_num_threads(threads)
    images, _ = generate("test", 16, seed=seed)
    preds = {"slow": Predictor.load("slow", assets=assets)}
    for i, e in enumerate(names):
        preds["fast" if i == 0 else f"fast@{e}"] = Predictor.load("fast", assets=assets, engine=e)
    fast_keys = [k for k in preds if k != "slow"]
    xs = {k: p.preprocessor.batch(images) for k, p in preds.items()}
    cases = {k: (p, xs[k][:1]) for k, p in preds.items()}
    views = preds["fast"].views
    if views == 1:  # a fast tier that sees one view: what a mirror pass (a batch of two) would add
        cases["fast+mirror"] = (preds["fast"], np.ascontiguousarray(
            np.concatenate([xs["fast"][:1], xs["fast"][:1, :, :, ::-1]])))
    res: dict[str, Any] = {"threads": threads, "repeats": repeats, "fast_views": views,
                           "fast_view_kinds": list(preds["fast"].view_kinds), "engines": names,
                           "input": {k: list(xs[k].shape[1:]) for k in ("slow", "fast")}, "models": {}}
    ref = preds["fast"].infer_tensor(xs["fast"])
    res["engine_differences"] = {}
    for k in fast_keys[1:]:
        diff = np.abs(preds[k].infer_tensor(xs[k]) - ref)
        res["engine_differences"][k] = {"frames": len(images), "max_d_m": float(diff[:, 0].max() * D_NORM),
                                        "max_theta_deg": float(diff[:, 1].max() * THETA_NORM),
                                        "max_score": float(diff[:, 2:].max()) if diff.shape[1] > 2 else 0.0}
    for p, x in cases.values():
        for _ in range(5):
            p.infer_tensor(x)
    for k, p in preds.items():
        for _ in range(3):
            p.infer_tensor(xs[k][:8])
    lat: dict[str, list[float]] = {k: [] for k in cases}
    thr: dict[str, list[float]] = {k: [] for k in preds}
    # Blocks of `block` calls of one model, the models' blocks alternating: drift in the machine's load hits
    # every model alike, and within a block a model runs warm, as it does where it is deployed (one model per
    # machine), instead of after the other model has evicted it from the caches.
    block = 10
    for _ in range(max(1, repeats // block)):
        for k, (p, x) in cases.items():
            p.infer_tensor(x)  # one unrecorded call: the block starts warm
            for _ in range(block):
                t = time.perf_counter()
                p.infer_tensor(x)
                lat[k].append(time.perf_counter() - t)
        for k, p in preds.items():
            p.infer_tensor(xs[k][:8])
            for _ in range(max(1, block // 2)):
                t = time.perf_counter()
                p.infer_tensor(xs[k][:8])
                thr[k].append(8 / (time.perf_counter() - t))
    for k in cases:
        a = np.array(lat[k]) * 1e3
        res["models"][k] = {"batch1_latency_ms_p50": float(np.median(a)),
                            "batch1_latency_ms_p90": float(np.quantile(a, 0.9)),
                            "batch1_latency_ms_mean": float(a.mean())}
        if k in thr:
            res["models"][k]["batch8_images_per_s"] = float(np.median(thr[k]))
    slow, fast = res["models"]["slow"], res["models"]["fast"]
    res["fast_over_slow_latency"] = fast["batch1_latency_ms_p50"] / slow["batch1_latency_ms_p50"]
    for k in fast_keys[1:]:
        row = res["models"][k]
        row["over_slow_latency"] = row["batch1_latency_ms_p50"] / slow["batch1_latency_ms_p50"]
    if "fast+mirror" in res["models"]:
        res["fast_mirror_over_slow_latency"] = (res["models"]["fast+mirror"]["batch1_latency_ms_p50"]
                                                / slow["batch1_latency_ms_p50"])
    res["fast_over_slow_throughput"] = fast["batch8_images_per_s"] / slow["batch8_images_per_s"]
    res["fast_faster_by"] = 1 - res["fast_over_slow_latency"]
    return res


def bench_renderer(n: int) -> dict[str, Any]:
    from perception.scenes import make_renderer

    r = make_renderer()
    poses = r.sample_poses(np.random.default_rng(0), n)
    r.render(poses[:8], np.random.default_rng(1))
    t = time.perf_counter()
    r.render(poses, np.random.default_rng(1))
    dt = time.perf_counter() - t
    c = r.camera
    return {"scene": r.scene, "images": n, "size": [c.width, c.height_px], "seconds": dt, "images_per_s": n / dt}


def _engines(text: str) -> list[str]:
    """``--engines``: each named engine resolved (and checked) before any work starts."""
    names = [quant_engine(e.strip()) for e in text.split(",") if e.strip()]
    if not names:
        raise PerceptionError("--engines names no engine")
    return names


def cmd_bench(args: argparse.Namespace) -> int:
    engines = _engines(args.engines)
    rend = bench_renderer(args.render_n)
    print(f"renderer ({rend['scene']}): {rend['images_per_s']:.0f} images/s at {rend['size'][0]}x{rend['size'][1]} "
          f"on one core ({rend['images']} images)")
    res = bench_models(_assets(args.assets), args.threads, args.repeats, engines=engines)
    res["renderer"] = rend
    print(f"models ({', '.join(f'{k} {v[1]}x{v[2]}' for k, v in res['input'].items())}), {res['threads']} threads, "
          f"{res['repeats']} calls each, in alternating blocks of 10; the fast tier's quantized engine: "
          f"{res['engines'][0]}")
    print(f"{'model':<14} {'batch-1 p50 (ms)':>17} {'p90 (ms)':>9} {'batch-8 (img/s)':>16}")
    for k, m in res["models"].items():
        b8 = f"{m['batch8_images_per_s']:>16.1f}" if "batch8_images_per_s" in m else f"{'':>16}"
        print(f"{k:<14} {m['batch1_latency_ms_p50']:>17.2f} {m['batch1_latency_ms_p90']:>9.2f} {b8}")
    for k, d in res["engine_differences"].items():
        print(f"{k}: latency x{res['models'][k]['over_slow_latency']:.2f} of the slow model's; its answers differ "
              f"from {res['engines'][0]}'s by up to {d['max_d_m']:.3f} m, {d['max_theta_deg']:.3f} deg, score "
              f"{d['max_score']:.4f} ({d['frames']} frames; the model card and the selector's table are "
              f"{QUANT_ENGINE}'s)")
    kinds = res["fast_view_kinds"]
    views = (f"its {len(kinds)} views ({', '.join(kinds)}; one batch of {len(kinds)}) and both heads included"
             if len(kinds) > 1 else
             f"one view; with a mirror pass x{res.get('fast_mirror_over_slow_latency', float('nan')):.2f}")
    print(f"fast / slow: latency x{res['fast_over_slow_latency']:.2f} ({100 * res['fast_faster_by']:.1f}% faster; "
          f"paper: 47.21%; {views}); throughput x{res['fast_over_slow_throughput']:.2f}")
    _write_json(res, args.json)
    if args.record:
        _update_card(_assets(args.assets), "benchmark", res)
    return 0


# -- calibrate / gap analysis -----------------------------------------------------------------------------------

def cmd_calibrate(args: argparse.Namespace) -> int:
    from perception.predictor import Predictor
    from perception.selector_calibration import CALIBRATION_IMAGES, calibrate_selector

    assets = _assets(args.assets)
    fast = Predictor.load("fast", assets=assets, threads=args.threads)
    slow = Predictor.load("slow", assets=assets, threads=args.threads)
    split, start, n = CALIBRATION_IMAGES
    cal, pairs = calibrate_selector(fast, slow, images=(split, start, args.n or n), seed=args.seed, delta=args.delta)
    out = Path(args.out) if args.out else assets / "selector_calibration.json"
    cal.save(out)
    if out.resolve() == (assets / "selector_calibration.json").resolve():
        _record_calibration(assets, cal, (split, start, args.n or n), args.seed)
    if args.pairs:
        np.savez_compressed(args.pairs, **pairs)  # type: ignore[arg-type]
        print(f"wrote {args.pairs}")
    print(cal.summary())
    print(f"wrote {out}")
    return 0


def _record_calibration(assets: Path, cal: Any, images: tuple[str, int, int], seed: int) -> None:
    """The model card says which images the shipped calibration was fitted on (its ``selector_calibration``
    section and the ``selector.calibration`` role of ``data``), as ``make models`` writes them."""
    from perception.selector_calibration import card_entry

    card = assets / "model_card.json"
    if not card.is_file():
        return
    data = json.loads(card.read_text())
    data["selector_calibration"] = card_entry(cal, images)
    for role in data.get("data", []):
        if role.get("role") == "selector.calibration":
            role.update(split=images[0], start=images[1], n=images[2], seed=seed)
    card.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    print(f"recorded the calibration images in {card}")


def _ptq_twin(assets: Path, threads: int) -> Any:
    """The slow model's weights quantized after training (static PTQ, observers on train images): the fast
    tier this project shipped before it had its own network, kept as a comparison."""
    import torch

    from perception.dataset import generate
    from perception.models import build_ptq_twin
    from perception.predictor import Predictor

    slow = Predictor.load("slow", assets=assets, threads=threads)
    images, _ = generate("train", 512, seed=0)
    model = build_ptq_twin(slow.eager.state_dict(), torch.from_numpy(slow.preprocessor.batch(images)))
    return Predictor(model, slow.preprocessor, "fast", identity="ptq-twin-of-" + str(slow.identity), trace=True)


def cmd_gap_analysis(args: argparse.Namespace) -> int:
    from perception.gap_analysis import analyze, format_analysis
    from perception.predictor import Predictor
    from perception.selector_calibration import paired_outputs

    assets = _assets(args.assets)
    slow = Predictor.load("slow", assets=assets, threads=args.threads)
    fast = _ptq_twin(assets, args.threads) if args.fast == "ptq" else Predictor.load("fast", assets=assets,
                                                                                      threads=args.threads)
    print(f"rendering {args.n} {args.split}-split images from {args.start} and running both tiers ...",
          file=sys.stderr)
    # a fast tier with a mirror view already answers with the mean of the frame's and its mirror image's: a
    # mirror pass would see the same views and agree with it exactly
    mirror = not args.no_mirror and "mirror" not in fast.view_kinds
    pairs = paired_outputs(fast, slow, args.split, args.start, args.n, seed=args.seed, mirror=mirror)
    res = analyze(pairs)
    res |= {"split": args.split, "start": args.start, "seed": args.seed, "fast": fast.identity, "slow": slow.identity}
    print(format_analysis(res, title=f"fast {fast.identity} vs slow {slow.identity} on {args.split} images "
                                     f"{args.start}..{args.start + args.n}"))
    _write_json(res, args.json)
    return 0


# -- robustness ------------------------------------------------------------------------------------------

def cmd_robustness(args: argparse.Namespace) -> int:
    from perception.dataset import generate
    from perception.predictor import Predictor
    from perception.robustness import check_names, format_robustness, robustness

    # checked before any model loads or frame renders
    names = None if args.perturbations == "all" else check_names([n.strip() for n in args.perturbations.split(",")])
    if args.n < 1:
        raise PerceptionError("--n must be >= 1")
    assets = _assets(args.assets)
    fast = Predictor.load("fast", assets=assets, threads=args.threads)
    slow = Predictor.load("slow", assets=assets, threads=args.threads)
    images, poses = generate("test", args.n, seed=args.seed)
    cond = poses.condition.astype(str)
    if args.condition == "all":
        keep = np.ones(len(cond), bool)
    elif args.condition == "day":
        keep = cond != "night"
    else:
        keep = cond == args.condition
    if not keep.any():
        raise PerceptionError(f"no {args.condition} frame among the first {args.n} test images")
    res = robustness(fast, slow, images[keep], poses.targets[keep], names)
    res |= {"split": "test", "seed": args.seed, "condition": args.condition}
    print(format_robustness(res, f"test split, {res['n']} {args.condition} frames of the first {args.n}; RMSE of "
                                 "each tier against the labels under each perturbation of the full frame"))
    _write_json(res, args.json)
    return 0


# -- side-by-side ------------------------------------------------------------------------------------------

def cmd_side_by_side(args: argparse.Namespace) -> int:
    """Real frames beside renders of their labelled poses (each frame's d, theta, s and condition)."""
    from PIL import Image

    from perception.dataset import read_folder
    from perception.runway import Poses
    from perception.scenes import make_renderer

    tf = read_folder(args.folder)
    r = make_renderer(args.scene)
    idx = [int(k) for k in args.frames.split(",")] if args.frames else list(range(0, len(tf), max(1, len(tf) // 4)))[:4]
    if not idx or max(idx) >= len(tf) or min(idx) < 0:
        raise PerceptionError(f"frames must lie in 0..{len(tf) - 1}")
    W, H = r.camera.width, r.camera.height_px
    sign = r.D_SIGN  # labels.csv has TaxiNet's d; the renderer takes its own
    poses = Poses(sign * tf.d[idx], tf.theta[idx], np.nan_to_num(tf.s[idx], nan=500.0),
                  np.asarray([tf.conditions[k] for k in idx]), np.ones(len(idx), dtype=bool),
                  np.clip(tf.cloud_type[idx], 0, 4))
    rendered = r.render(poses, np.random.default_rng(args.seed), noise=False)
    sheet = Image.new("RGB", (2 * W, H * len(idx)), "white")
    for row, k in enumerate(idx):
        sheet.paste(tf.read_image(k).convert("RGB").resize((W, H), Image.Resampling.LANCZOS), (0, row * H))
        sheet.paste(Image.fromarray(rendered[row]), (W, row * H))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(f"wrote {args.out}: {len(idx)} real frames of {args.folder} (left) and scene {r.scene} at their poses "
          "(right)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="edgecloud-perception", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    fmt = HelpFormatter

    g = sub.add_parser("generate", help="write runway images and a TaxiNet labels.csv", formatter_class=fmt)
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--split", choices=["train", "calibration", "test"], default="test", help="which split")
    g.add_argument("--n", type=int, default=100, help="images (independent poses)")
    g.add_argument("--seed", type=int, default=0, help="dataset seed")
    g.add_argument("--sequence", action="store_true", help="a taxiing run instead of independent poses")
    g.add_argument("--frames", type=int, default=300, help="sequence: frames")
    g.add_argument("--fps", type=float, default=10.0, help="sequence: frame rate")
    g.add_argument("--speed", type=float, default=5.0, help="sequence: ground speed (m/s)")
    g.add_argument("--s0", type=float, default=100.0, help="sequence: start downtrack position (m)")
    g.add_argument("--condition", choices=["morning", "afternoon", "overcast", "night"], default="afternoon",
                   help="sequence: lighting condition")
    g.add_argument("--no-occluder", action="store_true", help="sequence: no aircraft part in view")
    g.add_argument("--scene", choices=SCENES, default=None,
                   help="the renderer (default: the scene the shipped models were trained on)")
    g.set_defaults(func=cmd_generate)

    i = sub.add_parser("install", help="make a training run's assets the shipped models", formatter_class=fmt)
    i.add_argument("--from", dest="source", default="runs/models/assets", help="edgecloud-train's OUT/assets")
    i.add_argument("--assets", help=ASSETS_HELP)
    i.set_defaults(func=cmd_install)

    e = sub.add_parser("evaluate", help="both tiers on the test split, or on a TaxiNet-format folder",
                       formatter_class=fmt)
    e.add_argument("--assets", help=ASSETS_HELP)
    e.add_argument("--folder", help="a TaxiNet-format folder (labels.csv and its PNGs, such as the NASA ULI "
                                    "X-Plane frames) instead of the generated test split")
    e.add_argument("--n", type=int, default=2000, help="test images")
    e.add_argument("--seed", type=int, default=0, help="dataset seed")
    e.add_argument("--threads", type=int, default=2, help="torch threads")
    e.add_argument("--engine", default="auto", choices=("auto", *ENGINES),
                   help=f"the quantized engine the fast tier runs with (auto: {QUANT_ENGINE}, the model card's, "
                        "where torch has it)")
    e.add_argument("--json", help="write the figures to this file")
    e.add_argument("--record", action="store_true", help="also store them in the model card")
    e.set_defaults(func=cmd_evaluate)

    b = sub.add_parser("bench", help="fast vs slow latency and throughput, and renderer speed", formatter_class=fmt)
    b.add_argument("--assets", help=ASSETS_HELP)
    b.add_argument("--threads", type=int, default=2, help="torch threads (the same for both models)")
    b.add_argument("--repeats", type=int, default=100, help="timed batch-1 calls per model (in blocks of 10)")
    b.add_argument("--render-n", type=int, default=256, help="images for the renderer benchmark")
    b.add_argument("--engines", default="auto",
                   help=f"comma-separated quantized engines to time the fast tier under, side by side "
                        f"(auto, {', '.join(ENGINES)}; auto: {QUANT_ENGINE} where torch has it); the first is "
                        "the one compared with the slow model")
    b.add_argument("--json", help="write the figures to this file")
    b.add_argument("--record", action="store_true", help="also store them in the model card")
    b.set_defaults(func=cmd_bench)

    c = sub.add_parser("calibrate", help="refit the selector's calibration on its calibration images",
                       formatter_class=fmt)
    c.add_argument("--assets", help=ASSETS_HELP)
    c.add_argument("--n", type=int, default=0, help="calibration images (0: all of the protocol's)")
    c.add_argument("--seed", type=int, default=0, help="dataset seed")
    c.add_argument("--delta", type=float, default=0.05, help="share of pairs allowed outside Eq. coresetDNN")
    c.add_argument("--threads", type=int, default=2, help="torch threads")
    c.add_argument("--out", help="calibration JSON (default: ASSETS/selector_calibration.json)")
    c.add_argument("--pairs", help="also save the pairs (y_fast, y_slow, y_true, scores) as .npz")
    c.set_defaults(func=cmd_calibrate)

    v = sub.add_parser("side-by-side", help="real frames beside renders of their labelled poses", formatter_class=fmt)
    v.add_argument("--folder", required=True, help="a TaxiNet-format folder")
    v.add_argument("--frames", help="comma-separated frame indices (default: four spread over the folder)")
    v.add_argument("--scene", choices=SCENES, default=None, help="the renderer (default: the shipped scene)")
    v.add_argument("--seed", type=int, default=0, help="appearance seed of the renders")
    v.add_argument("--out", default="runs/side_by_side.png", help="the picture")
    v.set_defaults(func=cmd_side_by_side)

    a = sub.add_parser("gap-analysis", help="how well each score the edge has ranks frames by the loss gap",
                       formatter_class=fmt)
    a.add_argument("--assets", help=ASSETS_HELP)
    a.add_argument("--fast", choices=["shipped", "ptq"], default="shipped",
                   help="the fast tier: the shipped one, or a PTQ int8 twin of the slow model's weights")
    a.add_argument("--split", choices=["train", "calibration", "test"], default="test", help="which split")
    a.add_argument("--start", type=int, default=0, help="first image of the split")
    a.add_argument("--n", type=int, default=4000, help="images")
    a.add_argument("--seed", type=int, default=0, help="dataset seed")
    a.add_argument("--threads", type=int, default=2, help="torch threads")
    a.add_argument("--no-mirror", action="store_true", help="skip the mirrored pass (and the mirror score)")
    a.add_argument("--json", help="write the figures to this file")
    a.set_defaults(func=cmd_gap_analysis)

    r = sub.add_parser("robustness", help="both tiers' errors under exposure, colour, blur, JPEG and noise shifts",
                       formatter_class=fmt)
    r.add_argument("--assets", help=ASSETS_HELP)
    r.add_argument("--n", type=int, default=400, help="first test images")
    r.add_argument("--condition", choices=["all", "day", "morning", "afternoon", "overcast", "night"],
                   default="all", help="only these frames (day: all but night)")
    r.add_argument("--perturbations", default="all",
                   help="comma-separated names of perception.robustness.PERTURBATIONS, or all")
    r.add_argument("--seed", type=int, default=0, help="dataset seed")
    r.add_argument("--threads", type=int, default=2, help="torch threads")
    r.add_argument("--json", help="write the figures to this file")
    r.set_defaults(func=cmd_robustness)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (PerceptionError, ValueError, OSError) as exc:
        print(f"edgecloud-perception: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
