"""Learn to predict spline knots from IMU windows: a network + a spline layer, trained end to end.

    python -m train.learn_layer [--quick] [--dataset simulated|broad] [--model mlp|conv|gru]
    torchrun --nproc_per_node=2 -m train.learn_layer --quick        # DistributedDataParallel (gloo)

A network (``train.networks``) reads a window of gyroscope and accelerometer samples plus the
initial state (velocity and gravity direction in the window's first frame) and predicts N knot
tangents; :class:`torchspline.SplineLayer` maps them through Exp and evaluates the spline at the
window's query times. The loss compares the predicted relative rotation, angular velocity and (for
``se3``/``so3xr3``) position and velocity with the ground truth there (``train.imu_windows``), so
its gradient reaches the network through the spline's analytic backward.

Training: Adam with a cosine learning-rate decay; a global batch of ``--batch-size`` windows per
step, split evenly across ranks under torchrun (each rank averages its share and DDP averages
gradients, so a step equals the single-process step on the same global batch). A checkpoint is
written after every epoch and when ``--max-steps`` stops a run; ``--resume`` continues from it,
mid-epoch if need be, exactly as the uninterrupted run with the same ``--epochs`` would (the batch
order depends only on the seed and the epoch; the cosine schedule spans ``--epochs``). Outputs in ``--out``: ``checkpoint.pt``,
``summary.json``, ``loss_curves.png``, ``prediction.png``. The last line printed is
``final_loss=<validation loss>``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel

import torchspline as ts

from . import cli
from .broad import DEFAULT_DATA, load_trial
from .imu_windows import MotionWindows, broad_windows, predicted_motion, simulated_windows
from .networks import ARCHITECTURES, KnotPredictor

# The kinds of 3-D motion an IMU window can teach (the planar kinds have no 3-D rotation).
GROUPS = tuple(name for name in ts.splines.kind_names() if ts.kind_by_name(name, 3).rotation_matrix_size == 3)
# Error scales that make the loss terms dimensionless: an error of this size costs 1.
SCALES = {"rotation": 0.02, "angular_velocity": 0.1, "position": 0.02, "velocity": 0.1}  # rad, rad/s, m, m/s
PLOT_FILES = ("loss_curves.png", "prediction.png")  # the plots in --out (removed by a --no-plots run)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = cli.parser("train.learn_layer", __doc__.split("\n\n")[0])
    p.add_argument(
        "--dataset",
        choices=("simulated", "broad"),
        default="simulated",
        help="random ground-truth splines with simulated IMU, or windows of the BROAD trial",
    )
    p.add_argument(
        "--data",
        type=cli.existing_path,
        default=DEFAULT_DATA,
        metavar="PATH",
        help=f"BROAD CSV for --dataset broad (default: the bundled excerpt, data/broad/{DEFAULT_DATA.name})",
    )
    p.add_argument("--model", choices=ARCHITECTURES, default="conv", help="the network over the IMU window")
    p.add_argument("--group", choices=GROUPS, default="so3xr3", help="the spline the network predicts")
    p.add_argument("--knots", type=int, default=8, help="N, knots per window")
    p.add_argument("--order", type=int, default=4, help="spline order k")
    p.add_argument("--hidden", type=int, default=128, help="hidden width of the network")
    p.add_argument("--epochs", type=int, default=30, help="passes over the training windows")
    p.add_argument("--batch-size", type=int, default=64, help="global batch (split across ranks)")
    p.add_argument("--lr", type=float, default=3e-3, help="Adam learning rate (cosine decay to 0)")
    p.add_argument("--train-windows", type=int, default=4096, help="simulated training windows")
    p.add_argument("--val-windows", type=int, default=512, help="simulated validation windows")
    p.add_argument("--val-fraction", type=float, default=0.2, help="BROAD: the last part of the trial kept for validation")
    p.add_argument("--seed", type=int, default=0, help="seed of the data, the initialization and the batches")
    p.add_argument(
        "--dtype", choices=("float32", "float64"), default="float32", help="floating-point type of the network and the spline"
    )
    p.add_argument("--device", default="cpu", help="torch device (the gloo backend also runs CUDA tensors)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    p.add_argument(
        "--out", type=Path, default=Path("out/learn_layer"), help="output folder for the checkpoint, summary.json and plots"
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument(
        "--save-replicas", action="store_true", help="each rank writes OUT/replica_rank<r>.pt (its parameters and step losses)"
    )
    p.add_argument("--quick", action="store_true", help="a small run (< 1 min): 1024 windows, 6 epochs")
    p.add_argument(
        "--no-plots",
        action="store_true",
        help="write summary.json only (and remove this job's plots from an earlier run in --out)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_debug(p)
    args = p.parse_args(argv)
    if args.quick:
        args.train_windows, args.val_windows, args.epochs, args.batch_size = 1024, 128, 6, 32
    return args


# ---- distributed set-up ---------------------------------------------------------------------
@dataclass
class Ranks:
    """This process's place in the job (rank 0 of 1 without torchrun)."""

    rank: int = 0
    world_size: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0

    def mean(self, x: Tensor) -> Tensor:
        """The mean of x over ranks (x itself in one process)."""
        if self.world_size == 1:
            return x
        x = x.clone()
        dist.all_reduce(x)
        return x / self.world_size

    def sum(self, x: Tensor) -> Tensor:
        if self.world_size > 1:
            x = x.clone()
            dist.all_reduce(x)
        return x


def init_ranks() -> Ranks:
    """Join the process group torchrun describes in the environment (gloo, loopback)."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return Ranks()
    if sys.platform.startswith("linux"):
        os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")  # single-machine jobs stay on loopback
    dist.init_process_group("gloo")
    return Ranks(dist.get_rank(), dist.get_world_size())


# ---- data -----------------------------------------------------------------------------------
def load_windows(args: argparse.Namespace) -> tuple[MotionWindows, MotionWindows]:
    """Training and validation windows (float64; identical on every rank)."""
    if args.dataset == "simulated":
        train = simulated_windows(args.train_windows, seed=args.seed)
        val = simulated_windows(args.val_windows, seed=args.seed + 10_000)
        return train, val
    trial = load_trial(args.data)
    t0, t1 = float(trial.time[0]), float(trial.time[-1])
    split = t1 - args.val_fraction * (t1 - t0)
    # Disjoint in time: no validation window overlaps a training one.
    train = broad_windows(trial.window(None, split - t0), stride=0.05, seed=args.seed)
    val = broad_windows(trial.window(split), stride=0.25, seed=args.seed + 1)
    if args.quick:
        train = train.subset(slice(0, 256))
    return train, val


@dataclass
class Normalizer:
    """Per-channel standardization of the network inputs, from the training windows."""

    imu_mean: Tensor
    imu_std: Tensor
    state_mean: Tensor
    state_std: Tensor

    @classmethod
    def fit(cls, windows: MotionWindows) -> Normalizer:
        imu = windows.imu.flatten(0, 1)
        return cls(imu.mean(0), imu.std(0).clamp_min(1e-6), windows.state.mean(0), windows.state.std(0).clamp_min(1e-6))

    def __call__(self, windows: MotionWindows) -> tuple[Tensor, Tensor]:
        return (windows.imu - self.imu_mean) / self.imu_std, (windows.state - self.state_mean) / self.state_std

    def to(self, dtype: torch.dtype, device: torch.device | str) -> Normalizer:
        return Normalizer(*(x.to(device=device, dtype=dtype) for x in vars(self).values()))


def global_batches(n: int, batch_size: int, epoch: int, seed: int) -> list[Tensor]:
    """The epoch's global batches: a permutation that depends only on (seed, epoch), incomplete batch dropped."""
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 100_003 + epoch))
    return [order[i : i + batch_size] for i in range(0, n - batch_size + 1, batch_size)]


# ---- model and loss -------------------------------------------------------------------------
class SplineFromIMU(nn.Module):
    """KnotPredictor → SplineLayer: (imu, state, query times) → SplineEvaluation at those times."""

    def __init__(self, args: argparse.Namespace, samples: int, duration: float) -> None:
        super().__init__()
        segments = args.knots - args.order + 1
        if segments < 1:
            raise ValueError(f"--knots {args.knots} must be ≥ --order {args.order}")
        self.layer = ts.SplineLayer(args.group, args.knots, args.order, dt=duration / segments)
        self.net = KnotPredictor(args.model, samples, 6, 6, args.knots, self.layer.tangent_dim, args.hidden)

    def forward(self, imu: Tensor, state: Tensor, times: Tensor) -> ts.SplineEvaluation:
        # Rounding may put the last query a hair past t_max = W; clamping keeps it in range.
        return self.layer(self.net(imu, state), times.clamp(0.0, self.layer.t_max), derivatives=1)


def motion_errors(predicted: dict[str, Tensor], target: MotionWindows) -> dict[str, Tensor]:
    """Squared error norms (B, Q) per term: ‖Log(R̂ᵀR)‖², ‖ω̂ − ω‖², ‖p̂ − p‖², ‖v̂ − v‖²."""
    errors = {}
    for name, value in predicted.items():
        if name == "rotation":
            errors[name] = ts.so3.log(value.transpose(-1, -2) @ target.rotation).square().sum(-1)
        else:
            errors[name] = (value - getattr(target, name)).square().sum(-1)
    return errors


def window_loss(errors: dict[str, Tensor]) -> Tensor:
    """(B,) mean over query times of the scaled squared errors, summed over terms."""
    return sum(e.mean(-1) / SCALES[name] ** 2 for name, e in errors.items())


def predicted_motion_terms(group: str) -> tuple[str, ...]:
    """The loss terms of a group: orientation only for kinds without a position (so3)."""
    return tuple(SCALES) if ts.kind_by_name(group).position_dim is not None else ("rotation", "angular_velocity")


def evaluate(
    model: nn.Module, group: str, windows: MotionWindows, normalizer: Normalizer, ranks: Ranks, batch_size: int = 256
) -> dict[str, float]:
    """Validation loss and RMS errors over all windows (each rank takes every world_size-th one)."""
    mine = windows.subset(torch.arange(ranks.rank, len(windows), ranks.world_size))
    totals = torch.zeros(6, dtype=torch.float64)  # loss sum, 4 squared-error sums, count
    names = list(SCALES)
    with torch.no_grad():
        for i in range(0, len(mine), batch_size):
            batch = mine.subset(slice(i, i + batch_size))
            errors = motion_errors(predicted_motion(group, model(*normalizer(batch), batch.times)), batch)
            totals[0] += float(window_loss(errors).sum())
            for j, name in enumerate(names, start=1):
                if name in errors:
                    totals[j] += float(errors[name].mean(-1).sum())
            totals[5] += len(batch)
    totals = ranks.sum(totals)
    n = float(totals[5])
    result = {"loss": float(totals[0]) / n}
    units = {
        "rotation": ("rms_rotation_deg", 180 / math.pi),
        "angular_velocity": ("rms_angular_velocity_rad_s", 1.0),
        "position": ("rms_position_mm", 1000.0),
        "velocity": ("rms_velocity_m_s", 1.0),
    }
    for j, name in enumerate(names, start=1):
        if name in predicted_motion_terms(group):
            key, scale = units[name]
            result[key] = math.sqrt(float(totals[j]) / n) * scale
    return result


# ---- checkpoints ----------------------------------------------------------------------------
CHECKED_ARGS = ("dataset", "model", "group", "knots", "order", "hidden", "batch_size", "seed", "dtype")


def save_checkpoint(
    path: Path,
    module: nn.Module,
    optimizer,
    scheduler,
    step: int,
    history: dict,
    normalizer: Normalizer,
    args: argparse.Namespace,
) -> None:
    state = {
        "model": module.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "step": step,
        "history": history,
        "normalizer": vars(normalizer),
        "args": {k: getattr(args, k) for k in CHECKED_ARGS},
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)  # atomic: an interrupted save never leaves a truncated checkpoint


def load_checkpoint(path: Path, args: argparse.Namespace) -> dict:
    if not path.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {path}")
    state = torch.load(path, map_location="cpu", weights_only=False)
    changed = {k: (v, getattr(args, k)) for k, v in state["args"].items() if getattr(args, k) != v}
    if changed:
        raise ValueError(f"--resume: the checkpoint was trained with different settings {changed} (saved, now)")
    return state


# ---- training -------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    ranks = init_ranks()
    try:
        return _train(args, ranks)
    finally:
        if ranks.world_size > 1:
            dist.destroy_process_group()


def _train(args: argparse.Namespace, ranks: Ranks) -> dict:
    started = time.perf_counter()
    dtype = getattr(torch, args.dtype)
    if args.batch_size % ranks.world_size:
        raise ValueError(f"--batch-size {args.batch_size} must be divisible by the {ranks.world_size} ranks")
    out = args.out
    if ranks.main:
        out.mkdir(parents=True, exist_ok=True)
    train_set, val_set = load_windows(args)
    normalizer = Normalizer.fit(train_set).to(dtype, args.device)
    train_set, val_set = train_set.to(dtype, args.device), val_set.to(dtype, args.device)

    torch.manual_seed(args.seed)  # the same initial parameters on every rank (DDP also broadcasts them)
    module = SplineFromIMU(args, train_set.imu.shape[1], train_set.duration).to(device=args.device, dtype=dtype)
    model = DistributedDataParallel(module) if ranks.world_size > 1 else module
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    steps_per_epoch = len(train_set) // args.batch_size
    if steps_per_epoch == 0:
        raise ValueError(f"{len(train_set)} training windows are fewer than one batch of {args.batch_size}")
    total_steps = steps_per_epoch * args.epochs
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))
    )
    history = {"step_loss": [], "epoch": [], "train_loss": [], "val_loss": []}
    step = 0
    checkpoint = out / "checkpoint.pt"
    if args.resume:
        state = load_checkpoint(checkpoint, args)
        module.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, history = state["step"], state["history"]
        normalizer = Normalizer(**state["normalizer"]).to(dtype, args.device)
        if ranks.main:
            print(f"resumed from {checkpoint} at step {step} (epoch {step / steps_per_epoch:.2f})")

    baseline_errors = evaluate(_NoMotion(module), args.group, val_set, normalizer, ranks)
    baseline = baseline_errors.pop("loss")
    if ranks.main and not args.quiet:
        print(
            f"{args.dataset}: {len(train_set)} training / {len(val_set)} validation windows of "
            f"{train_set.duration:.2f} s, {train_set.imu.shape[1]} IMU samples each; {args.model} → "
            f"{args.knots} {args.group} knots (order {args.order}); {sum(p.numel() for p in module.parameters())} "
            f"parameters; {ranks.world_size} process(es); no-motion baseline loss {baseline:.3f}"
        )
    progress = cli.progress(total_steps, "training", unit="step", enabled=ranks.main and not args.quiet, initial=step)
    local_share = slice(ranks.rank, None, ranks.world_size)

    def stopped() -> bool:
        return step >= total_steps or (args.max_steps is not None and step >= args.max_steps)

    while not stopped():
        epoch, done_in_epoch = divmod(step, steps_per_epoch)
        model.train()
        # A resumed run continues inside its epoch: the order of batches depends on (seed, epoch) only.
        for batch_index in global_batches(len(train_set), args.batch_size, epoch, args.seed)[done_in_epoch:]:
            batch = train_set.subset(batch_index[local_share])
            errors = motion_errors(predicted_motion(args.group, model(*normalizer(batch), batch.times)), batch)
            loss = window_loss(errors).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            step += 1
            global_loss = float(ranks.mean(loss.detach()))  # = the loss of the whole global batch
            if not math.isfinite(global_loss):
                raise FloatingPointError(f"the training loss became {global_loss} at step {step}")
            history["step_loss"].append(global_loss)
            progress.update(1)
            progress.set_postfix(epoch=epoch + 1, loss=f"{global_loss:.3f}")
            if stopped():
                break
        if step % steps_per_epoch == 0:  # the epoch is complete: validate and log it
            model.eval()
            val = evaluate(model, args.group, val_set, normalizer, ranks)
            history["epoch"].append(epoch + 1)
            history["train_loss"].append(sum(history["step_loss"][-steps_per_epoch:]) / steps_per_epoch)
            history["val_loss"].append(val["loss"])
            if ranks.main and not args.quiet:
                progress.write(
                    f"epoch {epoch + 1}/{args.epochs}: train {history['train_loss'][-1]:.4f}  "
                    f"validation {val['loss']:.4f}  " + "  ".join(f"{k} {v:.4g}" for k, v in val.items() if k != "loss")
                )
        if ranks.main:
            save_checkpoint(checkpoint, module, optimizer, scheduler, step, history, normalizer, args)
    progress.close()

    model.eval()
    final = evaluate(model, args.group, val_set, normalizer, ranks)
    if args.save_replicas:
        torch.save(
            {"params": {k: v.detach().cpu() for k, v in module.state_dict().items()}, "step_loss": history["step_loss"]},
            out / f"replica_rank{ranks.rank}.pt",
        )
    summary = {
        "dataset": args.dataset,
        "model": args.model,
        "group": args.group,
        "knots": args.knots,
        "order": args.order,
        "world_size": ranks.world_size,
        "epochs_completed": step // steps_per_epoch,
        "steps": step,
        "batch_size": args.batch_size,
        "train_windows": len(train_set),
        "val_windows": len(val_set),
        "parameters": sum(p.numel() for p in module.parameters()),
        "baseline_val_loss": baseline,
        "baseline_val_errors": baseline_errors,
        "final_train_loss": history["train_loss"][-1] if history["train_loss"] else None,
        "final_val_loss": final["loss"],
        "val_errors": {k: v for k, v in final.items() if k != "loss"},
        "seconds": time.perf_counter() - started,
        "history": history,
        "checkpoint": str(checkpoint),
    }
    if ranks.main:
        if not args.no_plots:
            from . import learn_layer_plots

            learn_layer_plots.loss_curves(history, baseline, out / "loss_curves.png")
            learn_layer_plots.prediction(module, args.group, val_set, normalizer, out / "prediction.png")
        else:
            cli.remove_stale(out, PLOT_FILES)  # an earlier run's plots beside this summary would mislead
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        if not args.quiet:
            print(
                f"validation loss {final['loss']:.4f} (no-motion baseline {baseline:.4f}); "
                + ", ".join(f"{k} {v:.4g}" for k, v in summary["val_errors"].items())
                + f"; {summary['seconds']:.1f} s; outputs in {out}"
            )
        print(f"final_loss={final['loss']:.6g}")
    return summary


class _NoMotion(nn.Module):
    """The baseline: the spline of all-zero tangents (identity knots, no motion in the window)."""

    def __init__(self, module: SplineFromIMU) -> None:
        super().__init__()
        self.layer, self.shape = module.layer, (module.layer.num_knots, module.layer.tangent_dim)

    def forward(self, imu: Tensor, state: Tensor, times: Tensor) -> ts.SplineEvaluation:
        tangents = imu.new_zeros(imu.shape[0], *self.shape)
        return self.layer(tangents, times.clamp(0.0, self.layer.t_max), derivatives=1)


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.learn_layer"))
