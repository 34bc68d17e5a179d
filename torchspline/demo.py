"""A quick look at the library: a random SO(3)×R³ trajectory, evaluated densely, summarized and plotted.

    python -m torchspline.demo [--queries 100000] [--order 4] [--out out/demo]

Builds a smooth random trajectory (a random walk of rotation and position knots), evaluates value,
velocity and acceleration at evenly spaced query times with the O(k) recursion, cross-checks a
sample against the product-rule baseline, prints a short summary and writes ``trajectory.png``
(the 3-D path coloured by speed, and the body angular velocity over time).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

import torchspline as ts
from torchspline import _cli


def random_trajectory(num_knots: int, order: int, dt: float, seed: int) -> ts.SO3xR3Spline:
    """Rotation knots from a random walk of body-frame steps (~0.4 rad), positions from a smoothed walk."""
    g = torch.Generator().manual_seed(seed)
    steps = ts.so3.exp(0.4 * torch.randn(num_knots - 1, 3, generator=g, dtype=torch.float64))
    rotations = [torch.eye(3, dtype=torch.float64)]
    for step in steps:
        rotations.append(rotations[-1] @ step)
    velocity = torch.randn(num_knots, 3, generator=g, dtype=torch.float64).cumsum(0) * 0.3
    positions = (velocity * dt).cumsum(0)
    return ts.SO3xR3Spline(torch.stack(rotations), positions, order=order, dt=dt, trainable=False)


def run(
    queries: int = 100_000,
    order: int = 4,
    num_knots: int = 60,
    dt: float = 0.25,
    seed: int = 0,
    out: Path | None = Path("out/demo"),
) -> dict:
    """Evaluate the demo trajectory; returns the summary (also written as summary.json beside the plot)."""
    spline = random_trajectory(num_knots, order, dt, seed)
    t = torch.linspace(spline.t0, spline.t_max, queries, dtype=torch.float64)
    spline.evaluate(t[:100], derivatives=2)  # warm-up (allocator, caches)
    start = time.perf_counter()
    result = spline.evaluate(t, derivatives=2)
    seconds = time.perf_counter() - start
    assert result.velocity is not None and result.acceleration is not None  # derivatives=2

    sample = t[:: max(1, queries // 2000)]
    recursive, product = spline.evaluate(sample, 2), spline.evaluate(sample, 2, method="product")
    speed = result.velocity[:, :3].norm(dim=-1)
    angular_speed = result.velocity[:, 3:].norm(dim=-1)
    summary = {
        "order": order,
        "num_knots": num_knots,
        "dt_s": dt,
        "duration_s": spline.t_max - spline.t0,
        "queries": queries,
        "evaluate_seconds": seconds,
        "ns_per_query": seconds / queries * 1e9,
        "threads": torch.get_num_threads(),
        "path_length_m": float((result.value[1:, :3, 3] - result.value[:-1, :3, 3]).norm(dim=-1).sum()),
        "max_speed_m_s": float(speed.max()),
        "max_angular_speed_rad_s": float(angular_speed.max()),
        "max_angular_acceleration_rad_s2": float(result.acceleration[:, 3:].norm(dim=-1).max()),
        "max_abs_recursive_minus_product": {
            name: float((getattr(recursive, name) - getattr(product, name)).abs().max())
            for name in ("value", "velocity", "acceleration")
        },
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        summary["plot"] = str(_plot(t, result, out / "trajectory.png"))
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def _plot(t: torch.Tensor, result: ts.SplineEvaluation, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    step = max(1, t.numel() // 5000)  # plotting 10⁵ points adds nothing visible
    tt = t[::step].numpy()
    p = result.value[::step, :3, 3].numpy()
    assert result.velocity is not None  # run() evaluates with derivatives=2
    speed = result.velocity[::step, :3].norm(dim=-1).numpy()
    omega = result.velocity[::step, 3:].numpy()

    fig = plt.figure(figsize=(13, 5.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    points = ax.scatter(p[:, 0], p[:, 1], p[:, 2], c=speed, s=2, cmap="viridis")
    # Body axes every few seconds show the rotation part of the trajectory.
    R = result.value[::step, :3, :3].numpy()
    scale = 0.08 * float(max(p.max(0) - p.min(0)))
    for n in range(0, len(tt), max(1, len(tt) // 25)):
        for axis, color in zip(range(3), ("r", "g", "b")):
            d = R[n, :, axis] * scale
            ax.plot([p[n, 0], p[n, 0] + d[0]], [p[n, 1], p[n, 1] + d[1]], [p[n, 2], p[n, 2] + d[2]], color, lw=1)
    # Equal scale on all axes; an axis the path hardly extends along still gets at least 40 % of the
    # longest one (its limits widened about the path's centre), so that its tick labels have room;
    # the tick count follows each axis' length.
    from matplotlib.ticker import MaxNLocator

    lo, hi = p.min(0), p.max(0)
    sides = [max(float(x), 0.4 * float(max(hi - lo)), 1e-3) for x in hi - lo]
    limits = (ax.set_xlim, ax.set_ylim, ax.set_zlim)
    for axis, set_limits, centre, side in zip((ax.xaxis, ax.yaxis, ax.zaxis), limits, 0.5 * (lo + hi), sides):
        set_limits(float(centre) - side / 2, float(centre) + side / 2)
        axis.set_major_locator(MaxNLocator(nbins=max(3, round(8 * side / max(sides))), steps=(1, 2, 2.5, 5, 10)))
    ax.set_box_aspect(sides)
    fig.colorbar(points, ax=ax, shrink=0.6, pad=0.2, label="speed [m/s]")  # clear of the z label
    ax.set(title="position (body axes: x red, y green, z blue)", xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax.tick_params(labelsize=8, pad=1)
    ax.xaxis.labelpad = ax.yaxis.labelpad = ax.zaxis.labelpad = 6

    ax2 = fig.add_subplot(1, 2, 2)
    for axis, name in enumerate("xyz"):
        ax2.plot(tt, omega[:, axis], lw=1.2, label=f"ω_{name}")
    ax2.set(title="body angular velocity", xlabel="t [s]", ylabel="ω [rad/s]")
    ax2.grid(alpha=0.3)
    ax2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = _cli.parser("torchspline.demo", __doc__.splitlines()[0])
    parser.add_argument("--queries", type=int, default=100_000, help="number of query times (default 1e5)")
    parser.add_argument("--order", type=int, default=4, help="spline order k (default 4, cubic)")
    parser.add_argument("--knots", type=int, default=60, help="number of knots (default 60)")
    parser.add_argument("--dt", type=float, default=0.25, help="knot spacing in seconds (default 0.25)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random trajectory")
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    _cli.add_debug(parser)
    args = parser.parse_args(argv)
    if args.queries < 2:
        parser.error("--queries must be at least 2")
    s = run(args.queries, args.order, args.knots, args.dt, args.seed, args.out)
    diffs = s["max_abs_recursive_minus_product"]
    print(f"SO(3)×R³ spline: order {s['order']}, {s['num_knots']} knots, dt = {s['dt_s']} s, {s['duration_s']:.2f} s of motion")
    print(
        f"evaluated value + velocity + acceleration at {s['queries']:,} times in {s['evaluate_seconds'] * 1e3:.1f} ms "
        f"({s['ns_per_query']:.0f} ns/query, {s['threads']} threads)"
    )
    print(
        f"path length {s['path_length_m']:.2f} m, max speed {s['max_speed_m_s']:.2f} m/s, "
        f"max angular speed {s['max_angular_speed_rad_s']:.2f} rad/s, "
        f"max angular acceleration {s['max_angular_acceleration_rad_s2']:.2f} rad/s²"
    )
    print("recursive vs product rule, max abs difference: " + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))
    print(f"wrote {s['plot']} and {Path(s['plot']).with_name('summary.json')}")


if __name__ == "__main__":
    sys.exit(_cli.run_job(main, "torchspline.demo"))
