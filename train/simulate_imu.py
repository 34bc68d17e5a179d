"""Simulated IMU + motion-capture recordings of any length, in the BROAD CSV format, with their
ground truth beside them: for checking ``train.fit_imu`` on long recordings.

    python -m train.simulate_imu --duration 3600 --out out/sim/hour.csv     # an hour at 285.714 Hz
    python -m train.fit_imu --data out/sim/hour.csv                          # fit it
    python -m train.simulate_imu --duration 60 --out sim.csv.gz --full-calibration

The motion is a smooth random 6-DoF trajectory (:func:`train.imu_simulation.truth_spline`: a
random walk of knots every 0.25 s, about 2 rad/s and 0.4 m/s). The IMU has a lever arm, a time
offset against the motion capture, white noise and random-walk biases; ``--full-calibration`` adds
an IMU-to-body rotation and scale-and-misalignment matrices (otherwise identity, the default model
of fit_imu). The motion capture has white noise and dropouts. Writes FILE (the trial) and
FILE.truth.json (the calibration — the biases as their means over the recording —, the noise levels
and the settings).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from . import cli, imu_simulation
from .broad import write_trial

RATE = 285.714  # Hz, as BROAD


def truth_path(path: Path) -> Path:
    """Where the ground truth of the trial at ``path`` is written."""
    return path.with_name(path.name + ".truth.json")


def parse_args(argv=None):
    p = cli.parser("train.simulate_imu", __doc__.split("\n\n")[0])
    p.add_argument("--duration", type=cli.positive_float, required=True, help="seconds of recording")
    p.add_argument("--out", type=Path, required=True, help="the CSV to write (.csv or .csv.gz)")
    p.add_argument("--seed", type=int, default=0, help="seed of the trajectory, the calibration and the noise")
    p.add_argument("--rate", type=cli.positive_float, default=RATE, help="sample rate [Hz]")
    p.add_argument("--gyro-walk", type=float, default=1e-4, help="gyroscope bias random walk [rad/s/√s]")
    p.add_argument("--accel-walk", type=float, default=1e-3, help="accelerometer bias random walk [m/s²/√s]")
    p.add_argument("--dropouts", type=float, default=0.005, help="fraction of rows without motion capture")
    p.add_argument("--full-calibration", action="store_true", help="also an IMU-to-body rotation and intrinsics")
    cli.add_debug(p)
    args = p.parse_args(argv)
    if args.duration <= 0 or args.rate <= 0:
        p.error("--duration and --rate must be positive")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    tic = time.perf_counter()
    full = args.full_calibration
    calibration = imu_simulation.Calibration().ideal(rotation=not full, intrinsics=not full)
    trial, calibration, noise = imu_simulation.simulate_trial(
        args.seed,
        duration=args.duration,
        rate=args.rate,
        calibration=calibration,
        bias_walk=(args.gyro_walk, args.accel_walk),
        dropouts=args.dropouts,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_trial(trial, args.out)
    truth = {
        "calibration": {name: value.tolist() for name, value in calibration.as_dict().items()},
        "noise": noise.as_dict(),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "rows": len(trial),
        "mocap_dropouts": int((~trial.mocap_valid).sum()),
    }
    truth_path(args.out).write_text(json.dumps(truth, indent=2))
    print(f"wrote {len(trial)} rows ({truth['mocap_dropouts']} without mocap) to {args.out} in {time.perf_counter() - tic:.1f} s")
    return truth


if __name__ == "__main__":
    sys.exit(cli.run_job(main, "train.simulate_imu"))
