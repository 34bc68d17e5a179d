"""Trajectory optimization for a 6-DOF arm: a joint-space B-spline through end-effector targets.

    python -m train.robot_reach                     # 8 targets (about 10 s on one thread)
    python -m train.robot_reach --quick             # 3 targets, fewer steps (a few seconds)
    python -m train.robot_reach --orientations      # match the target orientations too

The robot is the shipped arm (torchspline/robots/arm6.urdf, pytorch-kinematics forward kinematics).
The trajectory is an :class:`~torchspline.RdSpline` of the six joint angles (order ``--order``,
knots every ``--knot-dt`` s) that starts and ends at rest in a home configuration: the first and
last k − 1 knots are held at home (at t0 a uniform B-spline depends on its first k − 1 knots only,
and so do its derivatives up to order k − 2; likewise at t_max), every other knot is optimized.
The targets are end-effector positions (and, with ``--orientations``, orientations) ``--segment-time``
apart, with twice that for the legs from home and back (they start and stop the arm). They are the
forward kinematics of a random walk of joint configurations within the joint limits, with steps
small enough to be reachable in one segment time. The optimization starts from the robot standing
still at home.

Loss (each term logged; the smoothness integral is exact, :func:`torchspline.priors.quadratic_integral`;
the penalty integrals over [t0, t_max] are by dense sampling, ``--samples`` points):

    target       mean_j ‖p(t_j) − p̂_j‖² / (1 cm)²
    orientation  mean_j ‖Log(R̂_jᵀ R(t_j))‖² / (0.01 rad)²                 (with --orientations)
    smoothness   w_s ∫ ‖q̈‖² dt   (or ∫ ‖d³q/dt³‖² dt with --smoothness jerk)
    velocity     w_l ∫ Σ_i max(|q̇_i| − v_max,i, 0)² dt    (v_max from the URDF)
    acceleration w_l ∫ Σ_i max(|q̈_i| − a_max, 0)² dt      (a_max = --acc-limit, the URDF has none)
    position     w_l ∫ Σ_i (max(q_i − q_hi,i, 0)² + max(q_lo,i − q_i, 0)²) dt

minimized by Adam (``--steps``, learning rate decayed exponentially) and then L-BFGS with a
strong-Wolfe line search (``--lbfgs-steps``) on the spline's trainable ``delta``. The orientation
term is ramped in linearly over the first half of the Adam steps (logged with its current weight):
positions first, which converge reliably from home, then orientations. With the full orientation
weight from the start, 2 of 8 seeds ended in local minima 150–250 mm off (another branch of the
arm's inverse kinematics). Writes
``summary.json`` and ``robot_reach.png`` (joint positions, velocities and accelerations with their
limits, target times marked; the end-effector path with the targets) and ``convergence.png`` to
``--out``; prints target errors (mm), the largest limit violations (measured on a grid 10× finer
than the training samples) and, last, ``final_loss=<number>``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
from torchspline import kinematics

from . import cli
from .cli import pyplot, save_figure

# A comfortable home pose: shoulder tilted forward, elbow bent, tool pointing roughly down.
HOME = (0.0, 0.3, 1.5, 1.2, 0.0, 0.0)
# Target configurations: a random walk from home, steps of up to TARGET_STEP per joint, kept within
# home ± TARGET_SPREAD and the joint limits; consecutive targets are thus reachable in one segment
# time within the velocity limits. The elbow stays bent (away from the stretched, singular arm) and
# the tool above the floor (TARGET_MIN_Z).
TARGET_STEP = (1.0, 0.4, 0.5, 0.5, 0.8, 0.8)
TARGET_SPREAD = (1.5, 0.5, 0.6, 0.6, 1.0, 1.0)
TARGET_MIN_Z = 0.15
POSITION_SCALE = 0.01  # m: a target error of 1 cm costs 1
ORIENTATION_SCALE = 0.01  # rad
TERMS = ("target", "orientation", "smoothness", "velocity", "acceleration", "position")


def make_targets(chain, count: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` reachable target poses (count, 4, 4) and the joint configurations they came from."""
    f = dict(dtype=chain.dtype)
    low, high = (torch.tensor(x, **f) for x in chain.get_joint_limits())
    home, spread, step = (torch.tensor(x, **f) for x in (HOME, TARGET_SPREAD, TARGET_STEP))
    low, high = torch.maximum(low, home - spread), torch.minimum(high, home + spread)
    configs, q = [], home
    while len(configs) < count:
        candidate = (q + step * (2 * torch.rand(6, generator=generator, **f) - 1)).clamp(low, high)
        if float(kinematics.forward_kinematics(chain, candidate)[2, 3]) >= TARGET_MIN_Z:
            q = candidate
            configs.append(q)
    q = torch.stack(configs)
    return kinematics.forward_kinematics(chain, q), q


class ReachProblem:
    """The spline, the targets and the loss terms (see the module docstring)."""

    def __init__(self, args, chain) -> None:
        dtype = chain.dtype
        self.args = args
        k = args.order
        self.duration = args.segment_time * (args.targets + 3)
        segments = max(1, round(self.duration / args.knot_dt))
        dt = self.duration / segments
        num_knots = segments + k - 1
        if num_knots <= 2 * (k - 1):
            raise ValueError(f"{num_knots} knots leave none free between the {k - 1} held at each end: use a smaller --knot-dt")
        home = torch.tensor(HOME, dtype=dtype)
        spline = ts.RdSpline(home.expand(num_knots, 6), order=k, dt=dt, t0=0.0, trainable=True)
        self.trajectory = kinematics.JointSpaceTrajectory(chain, spline)
        # Hold the first and last k − 1 knots at home (rest at both ends): their gradient is zeroed,
        # so Adam (zero moments → zero step) and L-BFGS (zero direction components) never move them.
        free = torch.ones(num_knots, 1, dtype=dtype)
        free[: k - 1] = 0
        free[num_knots - (k - 1) :] = 0
        spline.delta.register_hook(lambda g: g * free)

        g = torch.Generator().manual_seed(args.seed)
        self.target_poses, self.target_configs = make_targets(chain, args.targets, g)
        self.target_times = torch.arange(2, args.targets + 2, dtype=dtype) * args.segment_time
        self.samples = torch.linspace(0.0, self.duration, args.samples, dtype=dtype)
        self.acc_limit = torch.full((6,), args.acc_limit, dtype=dtype)

    @property
    def spline(self) -> ts.RdSpline:
        return self.trajectory.spline

    def terms(self, orientation_weight: float = 1.0) -> dict[str, torch.Tensor]:
        """The loss terms (tensors with a graph to ``delta``); the orientation term scaled by the weight."""
        a, tr = self.args, self.trajectory
        pose = tr.evaluate(self.target_times, derivatives=0).pose
        position_error = pose[:, :3, 3] - self.target_poses[:, :3, 3]
        terms = {"target": position_error.square().sum(-1).mean() / POSITION_SCALE**2}
        if a.orientations:
            angle = ts.so3.log(self.target_poses[:, :3, :3].transpose(-1, -2) @ pose[:, :3, :3])
            terms["orientation"] = orientation_weight * angle.square().sum(-1).mean() / ORIENTATION_SCALE**2
        joints = self.spline.evaluate(self.samples, derivatives=2)
        q, qd, qdd = joints.value, joints.velocity, joints.acceleration

        def integral(x: torch.Tensor) -> torch.Tensor:  # ∫ Σ_i x_i dt over the dense samples
            return x.sum(-1).mean() * self.duration

        hinge = torch.nn.functional.relu
        # Exact (closed form in the knots, ts.priors), not the sampled approximation of the penalties.
        terms["smoothness"] = a.smooth_weight * ts.priors.quadratic_integral(self.spline, 3 if a.smoothness == "jerk" else 2)
        terms["velocity"] = a.limit_weight * integral(hinge(qd.abs() - tr.velocity_limit).square())
        terms["acceleration"] = a.limit_weight * integral(hinge(qdd.abs() - self.acc_limit).square())
        terms["position"] = a.limit_weight * integral(
            hinge(q - tr.position_upper).square() + hinge(tr.position_lower - q).square()
        )
        return terms

    @torch.no_grad()
    def report(self) -> dict:
        """Target errors and limit violations, the latter on a grid 10× finer than the training one."""
        tr = self.trajectory
        pose = tr.evaluate(self.target_times, derivatives=0).pose
        error_mm = 1e3 * (pose[:, :3, 3] - self.target_poses[:, :3, 3]).norm(dim=-1)
        angle = ts.so3.log(self.target_poses[:, :3, :3].transpose(-1, -2) @ pose[:, :3, :3]).norm(dim=-1)
        fine = tr.spline.evaluate(torch.linspace(0.0, self.duration, 10 * self.args.samples, dtype=self.samples.dtype), 2)
        over = lambda x, limit: float((x.abs() - limit).clamp(min=0).max())  # noqa: E731
        return {
            "target_error_mm": error_mm.tolist(),
            "target_error_max_mm": float(error_mm.max()),
            "target_error_mean_mm": float(error_mm.mean()),
            "orientation_error_deg": torch.rad2deg(angle).tolist(),
            "orientation_error_max_deg": float(torch.rad2deg(angle).max()),
            "max_velocity_violation": over(fine.velocity, tr.velocity_limit),
            "max_acceleration_violation": over(fine.acceleration, self.acc_limit),
            "max_position_violation": max(
                float((fine.value - tr.position_upper).clamp(min=0).max()),
                float((tr.position_lower - fine.value).clamp(min=0).max()),
            ),
            "max_velocity_ratio": float((fine.velocity.abs() / tr.velocity_limit).max()),
            "max_acceleration_ratio": float((fine.acceleration.abs() / self.acc_limit).max()),
        }


def optimize(problem: ReachProblem, args) -> list[dict[str, float]]:
    """Adam, then L-BFGS; returns the loss terms after every Adam step and L-BFGS iteration."""
    params = [problem.spline.delta]
    log: list[dict[str, float]] = []

    def record(terms: dict[str, torch.Tensor], total: torch.Tensor, stage: str) -> None:
        log.append({"stage": stage, "loss": float(total), **{n: float(v.detach()) for n, v in terms.items()}})

    adam = torch.optim.Adam(params, lr=args.lr)
    # Decay to 1% of the initial rate: large early steps leave home quickly, small late ones settle.
    schedule = torch.optim.lr_scheduler.ExponentialLR(adam, gamma=0.01 ** (1 / max(args.steps, 1)))
    bar = cli.progress(args.steps, "Adam", unit="step", enabled=not args.quiet)
    for step in range(args.steps):
        adam.zero_grad()
        terms = problem.terms(orientation_weight=min(1.0, step / (0.5 * args.steps)))
        total = sum(terms.values())
        total.backward()
        adam.step()
        schedule.step()
        record(terms, total.detach(), "adam")
        bar.update(1)
        bar.set_postfix(loss=f"{log[-1]['loss']:.4g}", target=f"{log[-1]['target']:.3g}")
    bar.close()

    if args.lbfgs_steps > 0:
        # max_eval must be given: its default, max_iter·5/4 = 1, would leave the line search no
        # evaluations at all (it then returns step 0 and L-BFGS stalls).
        lbfgs = torch.optim.LBFGS(params, lr=1.0, max_iter=1, max_eval=25, history_size=20, line_search_fn="strong_wolfe")

        def closure():
            lbfgs.zero_grad()
            total = sum(problem.terms().values())
            total.backward()
            return total

        bar = cli.progress(args.lbfgs_steps, "L-BFGS", unit="it", enabled=not args.quiet)
        for _ in range(args.lbfgs_steps):
            lbfgs.step(closure)  # one iteration (with its line search) per call, so it can be logged
            with torch.no_grad():
                terms = problem.terms()
            record(terms, sum(terms.values()), "lbfgs")
            bar.update(1)
            bar.set_postfix(loss=f"{log[-1]['loss']:.4g}", target=f"{log[-1]['target']:.3g}")
        bar.close()
    return log


PLOT_FILES = ("robot_reach.png", "convergence.png")  # what plot() writes in --out (removed by a --no-plots run)


def plot(problem: ReachProblem, log: list[dict], out: Path) -> list[str]:
    plt = pyplot()

    tr = problem.trajectory
    with torch.no_grad():
        t = torch.linspace(0.0, problem.duration, 1500, dtype=problem.samples.dtype)
        ev = tr.evaluate(t, derivatives=2)
        reached = tr.evaluate(problem.target_times, derivatives=0).pose[:, :3, 3]
    t_np, names = t.numpy(), tr.joint_names
    target_t = problem.target_times.numpy()
    fig = plt.figure(figsize=(15, 9))
    grid = fig.add_gridspec(3, 2, width_ratios=(1.6, 1))
    rows = (
        ("position [rad]", ev.joints.value, (tr.position_lower, tr.position_upper)),
        ("velocity [rad/s]", ev.joints.velocity, (-tr.velocity_limit, tr.velocity_limit)),
        ("acceleration [rad/s²]", ev.joints.acceleration, (-problem.acc_limit, problem.acc_limit)),
    )
    for r, (label, values, (low, high)) in enumerate(rows):
        ax = fig.add_subplot(grid[r, 0])
        for i in range(6):
            color = f"C{i}"
            ax.plot(t_np, values[:, i].numpy(), color=color, lw=1.2, label=names[i].removesuffix("_joint"))
            # Limits per joint, dashed in the joint's colour (position limits only where they are in view).
            for bound in (float(low[i]), float(high[i])):
                if math.isfinite(bound) and (r > 0 or abs(bound) < 1.2 * float(values.abs().max())):
                    ax.axhline(bound, color=color, ls="--", lw=0.7, alpha=0.6)
        for tt in target_t:
            ax.axvline(tt, color="0.4", ls=":", lw=0.8)
        ax.set_ylabel(label)
        if r == 0:
            ax.set_title("joint trajectories (dashed: limits, dotted: target times)")
            ax.legend(ncol=3, fontsize=8, loc="upper left")
    ax.set_xlabel("t [s]")
    path = ev.pose[:, :3, 3].numpy()
    targets = problem.target_poses[:, :3, 3].numpy()
    for r, (a, b) in enumerate(((0, 1), (0, 2))):
        ax = fig.add_subplot(grid[r, 1])
        ax.plot(path[:, a], path[:, b], color="C0", lw=1.2, label="end effector")
        ax.plot(path[0, a], path[0, b], "ks", ms=6, label="home (start/end)")
        ax.plot(targets[:, a], targets[:, b], "o", mfc="none", mec="C3", ms=10, mew=1.5, label="targets")
        ax.plot(reached[:, a].numpy(), reached[:, b].numpy(), "x", color="C2", ms=7, label="at target times")
        for j, (x, y) in enumerate(targets[:, (a, b)]):
            ax.annotate(str(j + 1), (x, y), textcoords="offset points", xytext=(6, 6), fontsize=9)
        ax.set_xlabel("xyz"[a] + " [m]"), ax.set_ylabel("xyz"[b] + " [m]"), ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"end-effector path ({'xyz'[a]}{'xyz'[b]} projection)")
        if r == 0:
            ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[2, 1])
    speed = ev.twist[:, :3].norm(dim=-1).numpy()  # |v| = |ṗ|: Rᵀ preserves the norm
    ax.plot(t_np, speed, color="C0", lw=1.2)
    for tt in target_t:
        ax.axvline(tt, color="0.4", ls=":", lw=0.8)
    ax.set_xlabel("t [s]"), ax.set_ylabel("m/s"), ax.set_title("end-effector speed")
    fig.tight_layout()
    files = [save_figure(fig, out / "robot_reach.png", dpi=100)]

    fig, ax = plt.subplots(figsize=(8, 4.5))
    steps = range(1, len(log) + 1)
    for name in ("loss",) + TERMS:
        values = [entry.get(name) for entry in log]
        if values[0] is not None and max(values) > 0:
            # An inactive limit term is exactly 0: left out (a gap) rather than drawn at a floor.
            ax.semilogy(steps, [v if v > 0 else math.nan for v in values], lw=2 if name == "loss" else 1, label=name)
    # Down to 1e-9 of the initial loss: below that the terms are rounding noise (a term that has
    # just become active starts at ~1e-30).
    ax.set_ylim(bottom=1e-9 * log[0]["loss"])
    adam_steps = sum(entry["stage"] == "adam" for entry in log)
    if 0 < adam_steps < len(log):
        ax.axvline(adam_steps + 0.5, color="0.4", ls=":", lw=0.8)
        ax.text(adam_steps + 0.5, ax.get_ylim()[1], " L-BFGS →", va="top", fontsize=8)
    ax.set_xlabel("Adam step / L-BFGS iteration"), ax.set_ylabel("loss term"), ax.set_title("convergence")
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(save_figure(fig, out / "convergence.png", dpi=100))
    return files


def parse_args(argv=None):
    p = cli.parser("train.robot_reach", __doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/robot_reach"), help="output folder for summary.json and plots")
    p.add_argument("--quick", action="store_true", help="3 targets and fewer steps (seconds; for tests)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random target configurations")
    p.add_argument("--targets", type=int, default=None, help="number of targets (default: 8, quick 3)")
    p.add_argument("--orientations", action="store_true", help="match the target orientations too")
    p.add_argument("--steps", type=int, default=None, help="Adam steps (default: 800, quick 150)")
    p.add_argument("--lbfgs-steps", type=int, default=None, help="L-BFGS iterations after Adam (default: 150, quick 30)")
    p.add_argument("--lr", type=float, default=0.05, help="initial Adam learning rate [rad]")
    p.add_argument("--order", type=int, default=5, help="spline order k")
    p.add_argument("--knot-dt", type=float, default=0.25, help="knot spacing [s] (adjusted to whole segments)")
    p.add_argument(
        "--segment-time",
        type=float,
        default=0.8,
        help="seconds between targets (twice that from home to the first and from the last back)",
    )
    p.add_argument("--samples", type=int, default=None, help="dense samples for the integrals (default: 40 per s)")
    p.add_argument("--smoothness", choices=("acceleration", "jerk"), default="acceleration", help="penalize ∫‖q̈‖² or ∫‖d³q/dt³‖²")
    p.add_argument("--smooth-weight", type=float, default=1e-3, help="weight w_s of the smoothness integral")
    p.add_argument("--limit-weight", type=float, default=1e3, help="weight w_l of the limit penalties")
    p.add_argument("--acc-limit", type=float, default=4.0, help="joint acceleration limit [rad/s²], all joints")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (small ops: 1 is fastest)")
    p.add_argument(
        "--no-plots",
        action="store_true",
        help="write summary.json only (and remove this job's plots from an earlier run in --out)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    cli.add_debug(p)
    args = p.parse_args(argv)
    quick = args.quick
    defaults = {"targets": 3 if quick else 8, "steps": 150 if quick else 800, "lbfgs_steps": 30 if quick else 150}
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.samples is None:
        args.samples = max(50, round(40 * args.segment_time * (args.targets + 3)))
    if args.targets < 1:
        p.error("--targets must be at least 1")
    if args.order < 3:
        p.error("--order must be at least 3 (rest at both ends needs zero velocity from k − 1 held knots)")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    chain = kinematics.load_arm6(dtype=torch.float64)
    problem = ReachProblem(args, chain)
    s = problem.spline
    times = [round(t, 3) for t in problem.target_times.tolist()]
    print(
        f"arm6: {args.targets} targets ({'pose' if args.orientations else 'position'}) at {times} s; joint spline "
        f"k={s.order}, {s.num_knots} knots, dt={s.dt:.3g} s, duration {problem.duration:g} s; "
        f"{args.steps} Adam steps + {args.lbfgs_steps} L-BFGS iterations"
    )
    with torch.no_grad():
        initial_terms = {n: float(v) for n, v in problem.terms().items()}
    initial = problem.report()
    tic = time.perf_counter()
    log = optimize(problem, args)
    seconds = time.perf_counter() - tic
    with torch.no_grad():
        final_terms = {n: float(v) for n, v in problem.terms().items()}
    final = problem.report()
    summary = {
        "targets": args.targets,
        "orientations": args.orientations,
        "order": s.order,
        "num_knots": s.num_knots,
        "dt": s.dt,
        "duration": problem.duration,
        "target_times": problem.target_times.tolist(),
        "target_positions": problem.target_poses[:, :3, 3].tolist(),
        "target_configurations": problem.target_configs.tolist(),
        "joint_names": problem.trajectory.joint_names,
        "velocity_limits": problem.trajectory.velocity_limit.tolist(),
        "acceleration_limit": args.acc_limit,
        "steps": args.steps,
        "lbfgs_steps": args.lbfgs_steps,
        "seconds": seconds,
        "initial_loss": sum(initial_terms.values()),
        "final_loss": sum(final_terms.values()),
        "initial_loss_terms": initial_terms,
        "final_loss_terms": final_terms,
        "initial_target_error_max_mm": initial["target_error_max_mm"],
        "initial_target_error_mean_mm": initial["target_error_mean_mm"],
        **final,
        "log": log,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.no_plots:
        summary["plots"] = plot(problem, log, args.out)
    else:
        cli.remove_stale(args.out, PLOT_FILES)  # an earlier run's plots beside this summary would mislead
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))

    print(f"optimized in {seconds:.2f} s; loss {summary['initial_loss']:.6g} -> {summary['final_loss']:.6g}")
    print("  terms: " + ", ".join(f"{n} {v:.3g}" for n, v in final_terms.items()))
    print(
        f"  target position error: max {final['target_error_max_mm']:.3f} mm, mean {final['target_error_mean_mm']:.3f} mm "
        f"(initial max {initial['target_error_max_mm']:.1f} mm, mean {initial['target_error_mean_mm']:.1f} mm)"
    )
    if args.orientations:
        print(f"  target orientation error: max {final['orientation_error_max_deg']:.3f} deg")
    print(
        f"  max limit violation: velocity {final['max_velocity_violation']:.4f} rad/s, acceleration "
        f"{final['max_acceleration_violation']:.4f} rad/s², position {final['max_position_violation']:.4f} rad "
        f"(peak |q̇|/v_max {final['max_velocity_ratio']:.3f}, |q̈|/a_max {final['max_acceleration_ratio']:.3f})"
    )
    print(f"wrote {args.out / 'summary.json'}" + ("" if args.no_plots else " and plots"))
    print(f"final_loss={summary['final_loss']:.6g}")
    return summary


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.robot_reach"))
