"""Sliding-window estimation on a measurement stream: an SO(3)×R³ spline that grows at the front
with ``extend_to`` and forgets at the back with ``pop_front``.

    python -m train.sliding_window               # 20 s of data, a 2 s window, an update every 0.25 s
    python -m train.sliding_window --quick       # 4 s of data (a few seconds; for tests)
    python -m train.sliding_window --window 1 --update 0.1 --iterations 3
    python -m train.sliding_window --biases --compare-batch [--no-marginalize]   # window vs full batch
    python -m train.sliding_window --data data/broad/broad_10_slow_translation_A_30s.csv --duration 10 --compare-batch

Simulation. The ground truth is an analytic trajectory (not a spline, so the estimate also carries
a representation error): R(t) = Exp(φ(t)) and p(t) with sinusoidal components (up to ~1 rad and
~1 m, periods 2–9 s), body angular velocity ω = J_r(φ) φ̇, specific force a = Rᵀ(p̈ + g) with
g = 9.81 e_z (up). Measurements: poses at ``--pose-rate`` Hz (orientation Exp(n_R)·R, n_R ~ N(0,
σ_R² I); position p + n_p), gyroscope and accelerometer at ``--imu-rate`` Hz with white noise. The
IMU is calibrated (no biases unless ``--biases``), gravity known and held fixed.

Estimator (:class:`torchspline.estimation.online.SlidingWindowEstimator`). The spline (order
``--order``, knots every ``--dt`` s) starts with k knots at the first pose. Every ``--update`` seconds the measurements of that interval arrive, and

1. ``spline.extend_to(t_newest, fill="extrapolate")`` adds the knots the new data needs, initialized
   by continuing the last relative motion (a constant-velocity prediction);
2. ``spline.pop_front(c)`` drops the knots that only shape times before t_newest − ``--window``
   (t0 advances by c·dt, so every remaining knot keeps its time), and the measurements older than
   the new t0 are discarded (with marginalization, after they became the prior, see below);
3. an :class:`~torchspline.estimation.Problem` is built from the measurements in [t0, t_newest]
   (pose, gyroscope and accelerometer residuals weighted by their σ⁻², and the prior) and at most
   ``--iterations`` Levenberg–Marquardt iterations run on it, warm-started from the previous window
   (the kept knots) and the extrapolated new ones.

The problem is rebuilt each update because its variables (the knots) change size; the spline here is
not trainable, so no optimizer has to be re-created.

Knot spacing. ``--dt auto`` (the default) takes it from the IMU's bandwidth
(:func:`torchspline.fitting.suggest_imu_dt`) on the gyroscope and accelerometer samples of the
first ``max(--window, 10 s)`` of the stream only (all of it when the stream is shorter), never on
later data: a spline's knot grid is fixed when it starts, so an online estimator has to choose it
from what it has seen by then — live, that is a start-up period buffered before the first solve
(this replay then processes the stream from its start with that spacing). Motion that changes
character later is not followed; ``--dt S`` fixes the spacing instead. The choice and its reason
are printed and written to ``summary.json`` (``dt``, ``dt_requested``, ``dt_reason``). The window
must span at least k knot spacings (k·dt ≤ ``--window``), checked once dt is known.

Marginalization (on by default; ``--no-marginalize`` drops popped knots and their measurements
outright). Before knots are popped, the measurements of their segments and the previous prior are
linearized at the current estimate and the popped knots are eliminated by a Schur complement
(:func:`~torchspline.estimation.marginalize`): what those measurements said about the k − 1 knots
that stay and about the extra parameters becomes a Gaussian prior
(:class:`~torchspline.estimation.MarginalPrior`) in every later window. Without it, each window
rests on its own data alone: its oldest knots, constrained from one side, move between updates, and
quantities only observable over a longer span (biases, the gravity direction) are re-estimated from
the last ``--window`` seconds each time. ``--compare-batch`` solves all the data at once on the same
knot grid and reports how far the last window is from that batch solution (trajectory RMS,
parameters in the batch's own std).

Options: ``--biases`` simulates constant IMU biases and estimates them in the window; ``--data PATH``
runs on a recording instead (a BROAD CSV, a EuRoC folder or a ROS bag: motion-capture poses, IMU; biases and the gravity direction
estimated, errors taken against the motion capture; the σ defaults become train.fit_imu's).

Errors against the truth after every update: of the newest pose (at t_newest, the online estimate,
extrapolation-free but constrained from one side only) and RMS over the whole window (a dense grid
in [t0, t_newest]); orientation in degrees |Log(R̂ Rᵀ)|, position in mm. Writes ``summary.json`` and
``sliding_window.png`` (both errors over time, and the time per update) to ``--out``; the last
printed line is ``final_error=<RMS position error over the last window, mm>``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

import torchspline as ts
import torchspline.estimation as est
from torchspline.estimation.online import SensorModel, SlidingWindowEstimator, UpdateLog

from . import cli
from .cli import pyplot, save_figure

F64 = torch.float64
GRAVITY = (0.0, 0.0, 9.81)  # world "up", as est.AccelerometerResidual expects
# Ground truth: per axis amplitude, angular frequency (rad/s) and phase of φ(t) and p(t).
ROTATION_WAVES = ((0.6, 1.3, 0.0), (0.4, 2.1, 0.5), (1.0, 0.7, 1.0))  # rad
POSITION_WAVES = ((1.0, 0.9, 0.0), (0.8, 1.4, 1.0), (0.3, 2.9, 0.3))  # m
# --dt auto looks at the first max(--window, DT_PROBE_SECONDS) of the stream: one window alone is
# short for a spectrum (on 2 s of BROAD trial 10 the accelerometer's band is noise-limited and the
# choice 9 ms, on 10 s 19 ms), and waiting longer delays a live estimator's start for little gain.
DT_PROBE_SECONDS = 10.0
TRUE_BIASES = {"gyroscope": (0.01, -0.02, 0.015), "accelerometer": (0.1, -0.05, 0.08)}  # with --biases
# The σ defaults of the simulation, and of real data (--data; those of train.fit_imu).
SIGMA_DEFAULTS = {
    "simulated": {"orientation_sigma": 0.5, "position_sigma": 0.005, "gyro_sigma": 0.005, "accel_sigma": 0.05},
    "data": {"orientation_sigma": math.degrees(0.005), "position_sigma": 0.001, "gyro_sigma": 0.02, "accel_sigma": 0.2},
}


# ---- ground truth and measurements ------------------------------------------------------------
def _waves(t: Tensor, waves) -> tuple[Tensor, Tensor, Tensor]:
    """x(t) = A sin(w t + c) per axis and its first two derivatives: three (M, 3)."""
    A, w, c = (torch.tensor(col, dtype=t.dtype) for col in zip(*waves))
    arg = w * t[:, None] + c
    return A * arg.sin(), A * w * arg.cos(), -A * w**2 * arg.sin()


def true_state(t: Tensor) -> dict[str, Tensor]:
    """The ground truth at times t (M,): R (M, 3, 3), p (M, 3), body ω (M, 3), specific force (M, 3)."""
    phi, phi_dot, _ = _waves(t, ROTATION_WAVES)
    p, _, p_ddot = _waves(t, POSITION_WAVES)
    R = ts.so3.exp(phi)
    # d/dt Exp(φ) = Exp(φ) (J_r(φ) φ̇)^: the body angular velocity.
    omega = (ts.so3.right_jacobian(phi) @ phi_dot[..., None])[..., 0]
    g = torch.tensor(GRAVITY, dtype=t.dtype)
    force = (R.transpose(-1, -2) @ (p_ddot + g)[..., None])[..., 0]
    return {"R": R, "p": p, "omega": omega, "force": force}


def simulate(args) -> dict[str, tuple[Tensor, Tensor]]:
    """Noisy measurements over [0, duration]: sensor name → (times (M,), values)."""
    g = torch.Generator().manual_seed(args.seed)

    def noise(*shape, sigma):
        return sigma * torch.randn(*shape, generator=g, dtype=F64)

    def grid(rate):  # integer multiples of 1/rate, so that the stream splits them exactly
        return torch.arange(0, math.floor(args.duration * rate + 1e-9) + 1, dtype=F64) / rate

    t_pose, t_imu = grid(args.pose_rate), grid(args.imu_rate)
    bias = {name: torch.tensor(b if args.biases else (0.0, 0.0, 0.0), dtype=F64) for name, b in TRUE_BIASES.items()}
    pose, imu = true_state(t_pose), true_state(t_imu)
    R = ts.so3.exp(noise(len(t_pose), 3, sigma=math.radians(args.orientation_sigma))) @ pose["R"]
    p = pose["p"] + noise(len(t_pose), 3, sigma=args.position_sigma)
    return {
        "pose": (t_pose, ts.se3.from_rotation_translation(R, p)),
        "gyroscope": (t_imu, imu["omega"] + bias["gyroscope"] + noise(len(t_imu), 3, sigma=args.gyro_sigma)),
        "accelerometer": (t_imu, imu["force"] + bias["accelerometer"] + noise(len(t_imu), 3, sigma=args.accel_sigma)),
    }


def stream(measurements: dict[str, tuple[Tensor, Tensor]], update: float, duration: float):
    """Yield (t_now, {sensor: (times, values)}) with the measurements of (t_now − update, t_now]
    (the first batch includes t = 0), as they would arrive online."""
    steps = math.ceil(duration / update - 1e-9)
    for n in range(1, steps + 1):
        lo, hi = (n - 1) * update, min(n * update, duration)
        batch = {}
        for name, (t, x) in measurements.items():
            # Half-sample guards make the split independent of how n·update rounds.
            sel = (t <= hi + 1e-9) & ((t > lo + 1e-9) if n > 1 else torch.ones_like(t, dtype=torch.bool))
            batch[name] = (t[sel], x[sel])
        yield hi, batch


def batch_solution(estimator: SlidingWindowEstimator, measurements: dict, t_end: float, args) -> tuple[ts.SO3xR3Spline, dict]:
    """The full-batch estimate over [t_first, t_end] on the same knot grid: every measurement at
    once, started from the window's estimates (the knots as they left the window)."""
    s = estimator.spline
    spline = s.kind.make_spline(estimator.trajectory_knots(), order=s.order, dt=s.dt, t0=estimator.t_first)
    data = {name: (t[t <= t_end], x[t <= t_end]) for name, (t, x) in measurements.items()}
    problem = est.Problem(spline, estimator.model.residuals(data), estimator.parameters, spaces=estimator.model.spaces)
    result = est.solve(problem, max_iterations=args.batch_iterations)
    info = {"converged": result.converged, "iterations": result.num_iterations, "parameters": problem.parameters}
    info["std"], info["spaces"] = result.std, problem.spaces
    return spline, info


# ---- errors -----------------------------------------------------------------------------------
def truth_reference(t: Tensor) -> tuple[Tensor, Tensor]:
    """The simulated ground truth (R (M, 3, 3), p (M, 3)) at times t."""
    truth = true_state(t)
    return truth["R"], truth["p"]


@torch.no_grad()
def errors(spline: ts.SO3xR3Spline, t: Tensor, reference=truth_reference) -> tuple[Tensor, Tensor]:
    """Orientation error (deg) and position error (mm) of the estimate at times t (M,) against
    ``reference(t)`` → (R, p) (default: the simulated truth)."""
    value = spline.evaluate(t, 0).value
    R, p = reference(t)
    angle = ts.so3.log(value[..., :3, :3] @ R.transpose(-1, -2)).norm(dim=-1)
    return torch.rad2deg(angle), 1e3 * (value[..., :3, 3] - p).norm(dim=-1)


def _rms(x: Tensor) -> float:
    return float(x.square().mean().sqrt())


# ---- data sources -----------------------------------------------------------------------------
@dataclass
class Source:
    """What the estimator runs on: the measurements (sensor → (times, values), times from 0), the
    sensor model, the reference the errors are taken against, and a label."""

    measurements: dict[str, tuple[Tensor, Tensor]]
    model: SensorModel
    reference: object
    label: str


def sensor_information(args) -> dict:
    """The information of each sensor's block from the σ options (pose: [translation, rotation])."""
    pose = torch.tensor([args.position_sigma**-2] * 3 + [math.radians(args.orientation_sigma) ** -2] * 3, dtype=F64)
    return {"pose": pose, "gyroscope": args.gyro_sigma**-2, "accelerometer": args.accel_sigma**-2}


def simulated_source(args) -> Source:
    information = sensor_information(args)
    parameters = {}
    if args.biases:
        parameters = {"gyro_bias": torch.zeros(3, dtype=F64), "accel_bias": torch.zeros(3, dtype=F64)}
    model = SensorModel(information, torch.tensor(GRAVITY, dtype=F64), biases=args.biases, parameters=parameters)
    return Source(simulate(args), model, truth_reference, "simulated")


def broad_source(args) -> Source:
    """A recording (``--data``: BROAD CSV, EuRoC, bag; see torchspline.io) as a stream, times
    from its first stamp in the window, with the gyroscope and accelerometer biases and the gravity
    direction estimated in the window; errors against the poses (the nearest rotation and the
    interpolated position)."""
    from torchspline.calibration.initialization import initial_gravity, initial_knots

    recording = ts.io.load(args.data).window(args.start, args.duration).with_origin()
    imu = recording.imu
    if imu is None or recording.poses is None:
        raise ValueError(f"{args.data}: the sliding window needs IMU samples and poses")
    t_imu = recording.imu_times
    measurements = {
        "pose": (recording.pose_times, recording.poses.matrices()),
        "gyroscope": (t_imu, imu.gyro),
        "accelerometer": (t_imu, imu.accel),
    }
    information = sensor_information(args)
    parameters = {
        "gyro_bias": torch.zeros(3, dtype=F64),
        "accel_bias": torch.zeros(3, dtype=F64),
        "gravity": initial_gravity(recording, 9.81),
    }
    model = SensorModel(information, "gravity", biases=True, parameters=parameters, spaces={"gravity": est.Sphere(9.81)})
    return Source(measurements, model, lambda times: initial_knots(recording, times), str(args.data))


def window_too_short(window: float, order: int, dt: float) -> str | None:
    """Why a window cannot hold the spline (it must span k knot spacings), or None when it can."""
    if window < order * dt - 1e-12:  # the tolerance: a window of exactly k·dt, as given, is fine
        return (
            f"--window {window:g} s is shorter than the k = {order} knot spacings it must span: "
            f"k·dt = {order} × {dt:.4g} s = {order * dt:.4g} s (lengthen --window, or give a smaller --dt)"
        )
    return None


def knot_spacing(measurements: dict[str, tuple[Tensor, Tensor]], args) -> tuple[float, str]:
    """The knot spacing (s) and a line saying why.

    ``--dt auto``: :func:`torchspline.fitting.suggest_imu_dt` on the gyroscope and accelerometer
    samples of the first ``max(--window, DT_PROBE_SECONDS)`` seconds of the stream — what an online
    estimator has seen when it starts, not the future (see the module docstring); a number: that
    spacing as given. Raises ValueError when the window is shorter than k spacings."""
    if args.dt != "auto":
        dt, reason = cli.knot_spacing_option(args.dt, None, None, None, args.order)
    else:
        t, gyro = measurements["gyroscope"]
        t_accel, accel = measurements["accelerometer"]
        if len(t) == 0:
            raise ValueError("--dt auto: no IMU samples to choose the knot spacing from; give it with --dt S")
        used = t <= float(t[0]) + max(args.window, DT_PROBE_SECONDS) + 1e-9
        # Both sensors of one IMU share their stamps here; should they not, the gyroscope decides alone.
        same = torch.equal(t, t_accel)
        dt, why = cli.knot_spacing_option(args.dt, t[used], gyro[used], accel[used] if same else None, args.order)
        seen = float(t[used][-1] - t[0])
        reason = f"{why}; from the first {seen:.3g} s of the stream"
    problem = window_too_short(args.window, args.order, dt)
    if problem is not None:
        raise ValueError(problem if args.dt != "auto" else f"{problem}; --dt auto chose {dt:.4g} s: {reason}")
    return dt, reason


def run(
    args, progress: bool = True, source: Source | None = None, spacing: tuple[float, str] | None = None
) -> tuple[list[UpdateLog], SlidingWindowEstimator]:
    """Stream the measurements of ``source`` (default: the simulation, or ``--data``) through the
    estimator, one update per ``--update`` seconds; spacing: (dt, reason) as :func:`knot_spacing`
    returns it (default: chosen here). The estimator keeps ``source``, ``dt`` and ``dt_reason``."""
    source = source or (broad_source(args) if args.data else simulated_source(args))
    measurements = source.measurements
    dt, dt_reason = spacing or knot_spacing(measurements, args)
    t_pose, poses = measurements["pose"]
    estimator = SlidingWindowEstimator(
        poses[0],
        float(t_pose[0]),
        source.model,
        dt,
        order=args.order,
        window=args.window,
        iterations=args.iterations,
        function_tolerance=args.function_tolerance,
        marginalize=args.marginalize,
    )
    updates = list(stream(measurements, args.update, args.duration))
    bar = cli.progress(len(updates), "sliding window", unit="update", enabled=progress)
    logs = []
    for t_now, batch in updates:
        tic = time.perf_counter()
        result, info = estimator.update(t_now, batch)
        seconds = time.perf_counter() - tic
        s = estimator.spline
        t_new = torch.tensor([info["t_newest"]], dtype=F64)
        t_win = torch.linspace(s.t0, info["t_newest"], max(2, round((info["t_newest"] - s.t0) * 100) + 1), dtype=F64)
        new_rot, new_pos = errors(s, t_new, source.reference)
        win_rot, win_pos = errors(s, t_win, source.reference)
        logs.append(
            UpdateLog(
                time=info["t_newest"],
                t0=s.t0,
                num_knots=s.num_knots,
                knots_added=info["added"],
                knots_dropped=info["dropped"],
                measurements=info["measurements"],
                iterations=result.num_iterations,
                converged=result.converged,
                cost=result.cost,
                update_seconds=seconds,
                solve_seconds=result.seconds,
                newest_orientation_deg=float(new_rot[0]),
                newest_position_mm=float(new_pos[0]),
                window_orientation_rms_deg=_rms(win_rot),
                window_position_rms_mm=_rms(win_pos),
            )
        )
        bar.update(1)
        bar.set_postfix(
            t=f"{t_now:.2f}", knots=s.num_knots, pos_mm=f"{logs[-1].window_position_rms_mm:.2f}", ms=f"{1e3 * seconds:.0f}"
        )
    bar.close()
    estimator.source = source
    estimator.dt, estimator.dt_reason = dt, dt_reason
    return logs, estimator


@torch.no_grad()
def compare_with_batch(estimator: SlidingWindowEstimator, t_end: float, args) -> dict:
    """How far the last window's estimate is from the full-batch solution on the same interval
    (orientation in degrees and position in mm, RMS over a 100 Hz grid; parameters by norm)."""
    source = estimator.source
    batch, info = batch_solution(estimator, source.measurements, t_end, args)
    s = estimator.spline
    t = torch.linspace(s.t0, t_end, max(2, round((t_end - s.t0) * 100) + 1), dtype=F64)
    window_value = s.evaluate(t, 0).value
    rotation, position = errors(batch, t, lambda _: (window_value[:, :3, :3], window_value[:, :3, 3]))
    batch_rot, batch_pos = errors(batch, t, source.reference)
    return {
        "orientation_rms_deg": _rms(rotation),
        "position_rms_mm": _rms(position),
        "parameters": {n: float((v - info["parameters"][n]).norm()) for n, v in estimator.parameters.items()},
        # The difference in the batch's own std (tangent coordinates): what "close" means for a
        # parameter the data determine only weakly (accelerometer bias vs gravity tilt).
        "parameters_in_batch_std": {
            n: (info["spaces"][n].local(v, info["parameters"][n]) / info["std"][n]).tolist()
            for n, v in estimator.parameters.items()
        },
        "window_parameters": {n: v.tolist() for n, v in estimator.parameters.items()},
        "batch_parameters": {n: v.tolist() for n, v in info["parameters"].items()},
        "batch_orientation_error_rms_deg": _rms(batch_rot),
        "batch_position_error_rms_mm": _rms(batch_pos),
        "batch_converged": info["converged"],
        "batch_iterations": info["iterations"],
        "interval": [s.t0, t_end],
    }


PLOT_FILES = ("sliding_window.png",)  # what main() plots in --out (removed by a --no-plots run)


def plot(logs: list[UpdateLog], args, dt: float, path: Path) -> str:
    """The errors of the newest pose and over the window after every update, and the time per update."""
    plt = pyplot()

    t = [log.time for log in logs]
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot(t, [log.newest_orientation_deg for log in logs], ".-", label="newest pose")
    axes[0].plot(t, [log.window_orientation_rms_deg for log in logs], ".-", label="window RMS")
    axes[0].axhline(args.orientation_sigma, color="gray", ls=":", label="pose noise σ")
    axes[0].set_ylabel("orientation error [deg]")
    axes[1].plot(t, [log.newest_position_mm for log in logs], ".-", label="newest pose")
    axes[1].plot(t, [log.window_position_rms_mm for log in logs], ".-", label="window RMS")
    axes[1].axhline(1e3 * args.position_sigma, color="gray", ls=":", label="pose noise σ")
    axes[1].set_ylabel("position error [mm]")
    for ax in axes[:2]:
        ax.set_yscale("log")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    width = 0.8 * args.update
    axes[2].bar(
        t, [1e3 * log.update_seconds for log in logs], width=width, color="tab:green", label="update (extend, pop, solve)"
    )
    axes[2].bar(t, [1e3 * log.solve_seconds for log in logs], width=width * 0.5, color="tab:olive", label="solve")
    axes[2].set_ylabel("time per update [ms]")
    axes[2].set_xlabel("time of the newest measurement [s]")
    axes[2].legend(loc="upper right", fontsize=8)
    axes[2].grid(alpha=0.3)
    fig.suptitle(
        f"sliding window {args.window:g} s, update every {args.update:g} s, k = {args.order}, "
        f"knots every {dt:.4g} s, ≤ {args.iterations} LM iterations"
    )
    fig.tight_layout()
    return save_figure(fig, path)


# ---- command line -----------------------------------------------------------------------------
def parse_args(argv=None):
    p = cli.parser("train.sliding_window", __doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("out/sliding_window"), help="output folder for summary.json and the plot")
    p.add_argument("--quick", action="store_true", help="4 s of data (a few seconds; for tests)")
    p.add_argument("--duration", type=cli.positive_float, default=None, help="seconds of data (default: 20, quick 4)")
    p.add_argument("--window", type=cli.positive_float, default=2.0, help="window length [s]")
    p.add_argument("--update", type=cli.positive_float, default=0.25, help="seconds of new data per update")
    p.add_argument("--iterations", type=cli.nonnegative_int, default=5, help="the most Levenberg–Marquardt iterations per update")
    p.add_argument(
        "--function-tolerance",
        type=cli.nonnegative_float,
        default=1e-6,
        help="stop an update's solve when a step lowers the cost by less than this fraction",
    )
    p.add_argument("--order", type=int, default=4, help="spline order k")
    p.add_argument(
        "--dt",
        "--knot-dt",
        dest="dt",
        type=cli.auto_or_positive_float,
        default="auto",
        metavar="auto|S",
        help="knot spacing [s]; auto: from the IMU's bandwidth (torchspline.fitting.suggest_imu_dt) on the first "
        f"max(--window, {DT_PROBE_SECONDS:g} s) of the stream only, as an online estimator has to choose it "
        "(printed and in summary.json)",
    )
    p.add_argument("--pose-rate", type=cli.positive_float, default=20.0, help="pose measurements per second")
    p.add_argument("--imu-rate", type=cli.positive_float, default=200.0, help="gyroscope and accelerometer samples per second")
    p.add_argument(
        "--orientation-sigma",
        type=cli.positive_float,
        default=None,
        help="pose orientation noise [deg] (default 0.5, --data 0.29)",
    )
    p.add_argument(
        "--position-sigma", type=cli.positive_float, default=None, help="pose position noise [m] (default 0.005, --data 0.001)"
    )
    p.add_argument(
        "--gyro-sigma", type=cli.positive_float, default=None, help="gyroscope noise [rad/s] (default 0.005, --data 0.02)"
    )
    p.add_argument(
        "--accel-sigma", type=cli.positive_float, default=None, help="accelerometer noise [m/s²] (default 0.05, --data 0.2)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the measurement noise")
    p.add_argument(
        "--marginalize",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the information of popped knots as a Gaussian prior (else they are simply dropped)",
    )
    p.add_argument(
        "--compare-batch", action="store_true", help="also solve all data at once and report the last window's difference"
    )
    p.add_argument("--batch-iterations", type=cli.nonnegative_int, default=30, help="the most LM iterations of --compare-batch")
    p.add_argument("--biases", action="store_true", help="simulate constant IMU biases and estimate them in the window")
    p.add_argument(
        "--data",
        type=cli.existing_path,
        default=None,
        metavar="PATH",
        help="run on a recording (BROAD CSV, EuRoC folder, ROS bag) instead of the simulation",
    )
    p.add_argument(
        "--start",
        type=cli.nonnegative_float,
        default=None,
        help="with --data: the first sample time to use [s since its first stamp]",
    )
    p.add_argument("--threads", type=cli.positive_int, default=1, help="torch intra-op threads (small ops: 1 is fastest)")
    p.add_argument(
        "--no-plots",
        action="store_true",
        help="write summary.json only (and remove this job's plot from an earlier run in --out)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cli.add_debug(p)
    args = p.parse_args(argv)
    if args.duration is None:
        args.duration = 4.0 if args.quick else 20.0
    for name, value in SIGMA_DEFAULTS["data" if args.data else "simulated"].items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    # A spacing given explicitly is checked against the window here, before any work; an automatic
    # one once it is chosen (knot_spacing).
    problem = None if args.dt == "auto" else window_too_short(args.window, args.order, args.dt)
    if problem is not None:
        p.error(problem)
    if args.iterations < 1:
        p.error("--iterations must be at least 1")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    tic = time.perf_counter()
    source = broad_source(args) if args.data else simulated_source(args)
    dt, dt_reason = knot_spacing(source.measurements, args)
    print(
        f"sliding window: {args.duration:g} s of data (poses {args.pose_rate:g} Hz, IMU {args.imu_rate:g} Hz), "
        f"window {args.window:g} s, update every {args.update:g} s, SO(3)×R³ spline k={args.order}, "
        f"knots every {dt:.4g} s, ≤ {args.iterations} LM iterations\n  knot spacing: {dt_reason}"
    )
    logs, estimator = run(args, progress=not args.quiet, source=source, spacing=(dt, dt_reason))
    seconds = time.perf_counter() - tic
    update_ms = [1e3 * log.update_seconds for log in logs]
    last = logs[-1]
    summary = {
        "duration": args.duration,
        "window": args.window,
        "update": args.update,
        "order": args.order,
        "dt": dt,  # the knot spacing used
        "dt_requested": args.dt,  # "auto" or the spacing given
        "dt_reason": dt_reason,
        "knot_dt": dt,  # the name earlier summaries gave the spacing
        "iterations_max": args.iterations,
        "rates": {"pose_hz": args.pose_rate, "imu_hz": args.imu_rate},
        "sigmas": {
            "orientation_deg": args.orientation_sigma,
            "position_m": args.position_sigma,
            "gyro_rad_s": args.gyro_sigma,
            "accel_m_s2": args.accel_sigma,
        },
        "threads": args.threads,
        "num_updates": len(logs),
        "seconds": seconds,
        "update_ms_median": statistics.median(update_ms),
        "update_ms_max": max(update_ms),
        "iterations_mean": statistics.fmean(log.iterations for log in logs),
        "converged_fraction": statistics.fmean(log.converged for log in logs),
        "newest_orientation_rms_deg": math.sqrt(statistics.fmean(log.newest_orientation_deg**2 for log in logs)),
        "newest_position_rms_mm": math.sqrt(statistics.fmean(log.newest_position_mm**2 for log in logs)),
        "newest_position_max_mm": max(log.newest_position_mm for log in logs),
        "window_orientation_rms_deg_max": max(log.window_orientation_rms_deg for log in logs),
        "window_position_rms_mm_max": max(log.window_position_rms_mm for log in logs),
        "final_window_orientation_rms_deg": last.window_orientation_rms_deg,
        "final_window_position_rms_mm": last.window_position_rms_mm,
        "final_t0": last.t0,
        "final_num_knots": last.num_knots,
        "final_error": last.window_position_rms_mm,
        "data": estimator.source.label,
        "marginalize": args.marginalize,
        "parameters": {n: v.tolist() for n, v in estimator.parameters.items()},
        "updates": [vars(log) for log in logs],
    }
    if args.compare_batch:
        summary["batch_comparison"] = compare_with_batch(estimator, last.time, args)
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.no_plots:
        summary["plot"] = plot(logs, args, dt, args.out / PLOT_FILES[0])
    else:
        cli.remove_stale(args.out, PLOT_FILES)  # an earlier run's plot beside this summary would mislead
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))

    print(
        f"{len(logs)} updates in {seconds:.2f} s; per update median {summary['update_ms_median']:.1f} ms, "
        f"max {summary['update_ms_max']:.1f} ms, {summary['iterations_mean']:.1f} LM iterations on average "
        f"({100 * summary['converged_fraction']:.0f}% converged); last window: {last.num_knots} knots from "
        f"t0 = {last.t0:.2f} s"
    )
    print(
        f"  newest pose error (RMS over updates): {summary['newest_orientation_rms_deg']:.3f} deg, "
        f"{summary['newest_position_rms_mm']:.2f} mm (max {summary['newest_position_max_mm']:.2f} mm)"
    )
    print(
        f"  window RMS error, worst update: {summary['window_orientation_rms_deg_max']:.3f} deg, "
        f"{summary['window_position_rms_mm_max']:.2f} mm; last window: {last.window_orientation_rms_deg:.3f} deg, "
        f"{last.window_position_rms_mm:.2f} mm"
    )
    if args.compare_batch:
        c = summary["batch_comparison"]
        print(
            f"  last window vs the full batch solution ({'with' if args.marginalize else 'without'} marginalization): "
            f"{c['orientation_rms_deg']:.4f} deg, {c['position_rms_mm']:.3f} mm RMS"
            + "".join(
                f", {n} {d:.2e} ({max(abs(z) for z in c['parameters_in_batch_std'][n]):.2f} std)"
                for n, d in c["parameters"].items()
            )
        )
    print(f"wrote {args.out / 'summary.json'}" + ("" if args.no_plots else " and sliding_window.png"))
    print(f"final_error={summary['final_error']:.6g}")
    return summary


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.sliding_window"))
