"""`corrmamba train`: the paper's loss and schedule (``model/training.py``), scaled to a CPU budget, with
checkpoints and resume.

Checkpoints go to ``--out`` (outside the repo): ``last.pt`` (full: model, optimizer, step, RNG, the
learning-rate plan, every ``--ckpt-minutes``), ``best.pt`` (best validation AUC@10) and, at every
validation, the weights alone as ``step_<N>.pt`` (for a later selection on other sets). ``--resume``
continues from ``last.pt`` if it is there, else from the weights ``--init`` (default: the shipped ones)
with a fresh Adam, which gets a fresh warm-up (``--warmup``). Either way a run that ends at another
``--steps`` than the one planned re-plans its remaining schedule (``model.training.Plan``), so it still
decays to ``--final-lr`` at its last step. Logs: ``log.csv`` in ``--out`` (appended across resumes); tqdm on
stderr.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from model import checkpoint as ck
from model.geometry import INLIER_PX, INLIER_THRESHOLD, OUTLIER_PX
from model.network import CorrMamba, CorrMambaConfig, count_parameters
from model.training import (
    LOG_COLUMNS,
    Plan,
    datasets,
    drop_side,
    geo_after_default,
    lengths,
    log_row,
    make_optimizer,
    set_epoch,
    train_step,
    truncate_log,
    validate,
    validation_pairs,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, help="training HDF5 file(s), comma-separated")
    p.add_argument("--val", required=True, help="validation HDF5 file(s), comma-separated (all pairs, fixed)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, logs)")
    p.add_argument("--steps", type=int, default=20000, help="total optimizer steps")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt, else from --init")
    p.add_argument("--init", default=str(ck.DEFAULT_WEIGHTS), help="weights to start from on --resume "
                   "when OUT/last.pt is absent (default: shipped weights)")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--max-n", type=int, default=2000,
                   help="random subsample of larger sets (2000: the N of SIFT 2000 + NN that is deployed)")
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate")
    p.add_argument("--final-lr", type=float, default=1e-5, help="learning rate at the last step")
    p.add_argument("--warmup", type=int, default=None,
                   help="linear warm-up steps of a fresh optimizer (default: 5%% of the planned steps, at most "
                        "500); a resume from last.pt with the same --steps keeps its plan")
    p.add_argument("--geo-after", type=int, default=None,
                   help="steps before the geometric loss is switched on (default: 4%% of --steps, "
                        "the paper's 20k of 500k)")
    p.add_argument("--beta", type=float, default=0.5)
    p.add_argument("--label-threshold", type=float, default=INLIER_THRESHOLD,
                   help="training labels: inlier where the squared symmetric epipolar distance (normalized "
                        "coordinates) is below this (default: the reports' own threshold)")
    p.add_argument("--inlier-px", type=float, default=INLIER_PX,
                   help="files with pixel distances (`data posed`): inlier at most this many pixels (Sampson)")
    p.add_argument("--outlier-px", type=float, default=OUTLIER_PX,
                   help="... outlier at least this many; matches between are left out of the classification loss")
    p.add_argument("--side-dropout", type=float, default=0.5, help="probability of withholding side info")
    p.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True, help="bf16 autocast (AMX)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--ckpt-minutes", type=float, default=4.0)
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--val-pairs", type=int, default=None,
                   help="validate on this many pairs of --val, taken evenly (default: all)")
    p.add_argument("--val-method", default="poselib", help="estimator of the validation (as the reports)")
    p.add_argument("--val-threshold", type=float, default=0.0, help="logit threshold of the validation")
    p.add_argument("--fused", action=argparse.BooleanOptionalAction, default=True,
                   help="fused Adam (one kernel for all parameters)")
    p.add_argument("--model-config", type=json.loads, default=None, metavar="JSON",
                   help='network size as CorrMambaConfig fields, e.g. \'{"width": 32, "layers": 2, "clusters": 16}\' '
                        "(default: the paper's); a resume continues with the checkpoint's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--json", action="store_true")


def model_config(fields: dict | None) -> CorrMambaConfig:
    """--model-config's fields over the paper's defaults; an unknown field is an error, not ignored."""
    fields = fields or {}
    if not isinstance(fields, dict):
        raise ValueError(f"--model-config must be a JSON object, got {fields!r}")
    known = set(CorrMambaConfig.__dataclass_fields__)
    if set(fields) - known:
        raise ValueError(f"--model-config: unknown fields {sorted(set(fields) - known)}; known: {sorted(known)}")
    return CorrMambaConfig(**fields)


def same_config(cfg: CorrMambaConfig, ckpt: dict, path: str | Path, asked: bool) -> CorrMambaConfig:
    """The checkpoint's config, which a resume continues with; a --model-config that differs is an error."""
    saved = CorrMambaConfig.from_dict(ckpt["config"])
    if asked and saved != cfg:
        raise ValueError(f"--model-config {cfg.to_dict()} differs from {path}'s {saved.to_dict()}")
    return saved


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from model.data.dataset import BucketBatchSampler, collate_padded

    torch.set_num_threads(args.threads or int(os.environ.get("CORRMAMBA_THREADS", 0)) or os.cpu_count() or 2)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    geo_after = geo_after_default(args.steps) if args.geo_after is None else args.geo_after

    train_ds = datasets(args.data, args.max_n, args.seed, label_threshold=args.label_threshold,
                        inlier_px=args.inlier_px, outlier_px=args.outlier_px)
    val_pairs = validation_pairs(args.val, args.val_pairs, args.max_n, args.inlier_px, args.outlier_px)
    sampler = BucketBatchSampler(lengths(train_ds, args.max_n), args.batch, shuffle=True, seed=args.seed)
    loader = DataLoader(train_ds, batch_sampler=sampler, collate_fn=collate_padded, num_workers=0)

    def adam(params) -> torch.optim.Adam:
        return make_optimizer(params, args.lr, args.fused)

    def fresh_plan(start: int) -> Plan:
        warm = min(500, int(0.05 * (args.steps - start))) if args.warmup is None else args.warmup
        return Plan(start, args.steps, args.lr, args.final_lr, max(warm, 0))

    cfg = model_config(args.model_config)
    model = CorrMamba(cfg)
    opt = adam(model.parameters())
    step, best, wall_before, seen_before = 0, -1.0, 0.0, 0
    plan = fresh_plan(0)
    gen = torch.Generator().manual_seed(args.seed)
    last = out_dir / "last.pt"
    if args.resume and last.exists():
        ckpt = ck.read_checkpoint(last)
        model = CorrMamba(same_config(cfg, ckpt, last, args.model_config is not None))
        model.load_state_dict(ckpt["state_dict"])
        opt = adam(model.parameters())
        opt.load_state_dict(ckpt["optimizer"])
        step, best, wall_before = int(ckpt["step"]), float(ckpt.get("best", -1.0)), float(ckpt.get("wall_s", 0))
        seen_before = int(ckpt.get("sets_seen", 0))
        torch.set_rng_state(ckpt["rng"])
        gen.set_state(ckpt["gen_rng"])
        saved = ckpt.get("plan")
        if saved is not None and saved["end"] == args.steps and saved["peak"] == args.lr:
            plan = Plan(**saved)
        elif saved is not None and step < saved["end"]:
            # A new budget mid-plan: decay from the current rate to --final-lr at the new end (Adam is warm).
            plan = Plan(step, args.steps, Plan(**saved).lr(step), args.final_lr, 0)
        else:  # the old plan had ended (its rate is at --final-lr): a new segment with its own warm-up
            plan = fresh_plan(step)
        print(f"resumed from {last} at step {step}; plan {plan.as_dict()}", file=sys.stderr)
    elif args.resume and Path(args.init).exists():
        model, ckpt = ck.load_model(args.init)
        same_config(cfg, ckpt, args.init, args.model_config is not None)
        opt = adam(model.parameters())
        step = int(ckpt.get("step", 0))
        wall_before = float(ckpt.get("wall_s", 0.0))
        seen_before = int(ckpt.get("sets_seen", 0))
        plan = fresh_plan(step)
        print(f"no {last}: continuing from weights {args.init} (step {step}) with a fresh Adam; plan "
              f"{plan.as_dict()}", file=sys.stderr)
    seen = seen_before
    model.train()
    print(f"CorrMamba {count_parameters(model)} parameters; steps {step}->{args.steps}; {len(val_pairs)} "
          f"validation pairs", file=sys.stderr)

    command = "corrmamba train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else ""
    meta = {"command": command, "data": args.data, "val": args.val, "batch": args.batch, "max_n": args.max_n,
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                       f"torch {torch.__version__}, threads {torch.get_num_threads()}",
            "bf16": args.bf16, "seed": args.seed, "max_n_train": args.max_n, "val_method": args.val_method,
            "val_threshold": args.val_threshold, "label_threshold": args.label_threshold,
            "inlier_px": args.inlier_px, "outlier_px": args.outlier_px}

    def save(path: Path, metrics: dict) -> None:
        ck.save_checkpoint(path, model, version=f"0.1.0+step{step}", trained=True, step=step, best=best,
                           optimizer=opt.state_dict(), rng=torch.get_rng_state(), gen_rng=gen.get_state(),
                           wall_s=wall_before + time.time() - t0, meta=meta, metrics=metrics, plan=plan.as_dict(),
                           sets_seen=seen)

    def snapshot(path: Path, metrics: dict) -> None:
        ck.save_checkpoint(path, model, version=f"0.1.0+step{step}", trained=True, step=step,
                           wall_s=wall_before + time.time() - t0, meta=meta, metrics=metrics, sets_seen=seen)

    log_path = out_dir / "log.csv"
    new_log = not log_path.exists()
    if not new_log:
        truncate_log(log_path, step)
    logf = open(log_path, "a", newline="")
    writer = csv.writer(logf)
    if new_log:
        writer.writerow(LOG_COLUMNS)
    # A start row (no loss, no validation) marks where this run took over: the exact boundary for
    # ``model.training.read_logs`` when another run directory holds the steps before.
    writer.writerow(log_row(step=step, lr=plan.lr(step), wall_s=wall_before, sets_seen=seen, skipped=0))
    t0 = time.time()
    last_save, tick, tick_step = t0, t0, step
    metrics: dict = {}
    skipped = 0
    bar = tqdm(total=args.steps, initial=step, file=sys.stderr, dynamic_ncols=True, mininterval=5)
    while step < args.steps:
        sampler.set_epoch(step)
        set_epoch(train_ds, step)
        for batch in loader:
            if step >= args.steps:
                break
            lr = plan.lr(step)
            for g in opt.param_groups:
                g["lr"] = lr
            side = drop_side(batch["side"], args.side_dropout, gen)
            beta = args.beta if step >= geo_after else 0.0
            _, parts = train_step(model, opt, batch, side, beta, args.bf16)
            step += 1
            seen += int(batch["x"].shape[0])
            skipped += int(parts["skipped"])
            bar.update(1)
            now = time.time()
            if step % args.log_every == 0 or step == 1:
                sps = (step - tick_step) / max(now - tick, 1e-9)
                tick, tick_step = now, step
                bar.set_postfix(loss=f"{parts['loss']:.3f}", cls=f"{parts['cls']:.3f}", sps=f"{sps:.2f}")
                writer.writerow(log_row(step=step, loss=parts["loss"], cls=parts["cls"], geo=parts["geo"], lr=lr,
                                        steps_per_s=sps, wall_s=wall_before + now - t0, sets_seen=seen,
                                        skipped=skipped))
                logf.flush()
            if step % args.val_every == 0 or step == args.steps:
                metrics = validate(model, val_pairs, args.bf16, args.val_threshold, args.val_method)
                writer.writerow(log_row(step=step, lr=lr, wall_s=wall_before + time.time() - t0, sets_seen=seen,
                                        skipped=skipped, **{k: metrics[k] for k in (
                                            "val_auc5", "val_auc10", "val_auc20", "val_precision", "val_recall")}))
                logf.flush()
                print(f"step {step}: " + json.dumps(metrics), file=sys.stderr)
                if metrics["val_auc10"] > best:
                    best = metrics["val_auc10"]
                    save(out_dir / "best.pt", metrics)
                snapshot(out_dir / f"step_{step}.pt", metrics)
                save(last, metrics)
                last_save = time.time()
            elif now - last_save > 60 * args.ckpt_minutes:
                save(last, metrics)
                last_save = time.time()
    bar.close()
    save(last, metrics)
    logf.close()
    summary = {"steps": step, "sets_seen": seen, "skipped_steps": skipped, "best_val_auc10": best,
               "wall_s": wall_before + time.time() - t0,
               "out": str(out_dir), **metrics}
    if args.json:
        print(json.dumps(summary))
    else:
        print(json.dumps(summary), file=sys.stderr)
    return 0
