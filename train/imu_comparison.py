"""``python -m train.fit_imu --compare``: the same fit by Levenberg–Marquardt with autograd
Jacobians and by Adam, from the same start as the analytic fit (a comparison of the solvers, not
part of the calibration)."""

from __future__ import annotations

import copy
import time

import torch

import torchspline.estimation as est
from torchspline.calibration.imu_poses import ImuPoseCalibration

from . import cli


def adam_fit(initial: est.Problem, args, progress: bool = False) -> dict:
    """Adam on the same cost from the same start: a trainable copy of the spline, and each free
    parameter as its space's retraction of a leaf tangent step (so gravity stays on its sphere).

    The learning rates are per group (knot tangents, biases, lever arm, intrinsics, rotations
    ``--adam-lr``, a free gravity vector 10×, the time offset 0.1×), since Adam's steps are about lr
    in every coordinate whatever its scale."""
    s0 = initial.spline
    spline = s0.kind.make_spline(s0.knots, order=s0.order, dt=s0.dt, t0=s0.t0, trainable=True)
    knot_params = list(spline.parameters())
    start, spaces = initial.parameters, initial.spaces
    steps = {n: start[n].new_zeros(spaces[n].tangent_dim(start[n])).requires_grad_(True) for n in initial.free}

    def current() -> dict[str, torch.Tensor]:
        return {n: spaces[n].retract(v, steps[n]) if n in steps else v for n, v in start.items()}

    def rate(name: str) -> float:
        if name == "time_offset":
            return 0.1 * args.adam_lr
        if name == "gravity" and spaces[name].name == "euclidean":
            return 10 * args.adam_lr
        return args.adam_lr

    optimizer = torch.optim.Adam(
        [{"params": knot_params, "lr": args.adam_lr}] + [{"params": [h], "lr": rate(n)} for n, h in steps.items()]
    )
    bar = cli.progress(args.adam_steps, "Adam", unit="step", enabled=progress)
    costs, stopped, tic = [], "", time.perf_counter()
    for step in range(args.adam_steps):
        optimizer.zero_grad()
        params = current()
        try:
            cost = sum(res.cost(res.residuals(spline, params)) for res in initial.residuals)
        except est.TimeOutOfRange as error:
            stopped = str(error)
            break
        cost.backward()
        optimizer.step()
        costs.append(float(cost.detach()))
        bar.update(1)
        bar.set_postfix(cost=f"{costs[-1]:.6g}")
        if step % 50 == 49:
            spline.retract_()
    bar.close()
    seconds = time.perf_counter() - tic
    with torch.no_grad():
        params = current()
        final = float(sum(res.cost(res.residuals(spline, params)) for res in initial.residuals))
    return {
        "steps": len(costs),
        "seconds": seconds,
        "final_cost": final,
        "cost_curve": costs,
        "stopped_early": stopped,
        "time_offset_s": float(params["time_offset"]),
        "gyro_bias": params["gyro_bias"].tolist(),
    }


def compare(session: ImuPoseCalibration, initial: est.Problem, analytic: est.SolverResult, analytic_seconds: float, args) -> dict:
    """LM with analytic Jacobians (done), LM with jacfwd Jacobians, and Adam — same data, same start
    (``initial``: a copy of the session's problem before the fit)."""
    problem = copy.deepcopy(initial)
    result, seconds = session.fit(problem, jacobians="autograd", progress=not args.quiet)
    adam = adam_fit(initial, args, progress=not args.quiet)
    return {
        "lm_analytic": {"seconds": analytic_seconds, "final_cost": analytic.cost, "iterations": analytic.num_iterations},
        "lm_autograd": {
            "seconds": seconds,
            "final_cost": result.cost,
            "iterations": result.num_iterations,
            "time_offset_s": float(problem.parameters["time_offset"]),
        },
        "adam": adam,
    }
