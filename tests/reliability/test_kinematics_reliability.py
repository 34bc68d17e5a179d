"""Reliability of ``torchspline.kinematics`` — the only reliability module that imports
pytorch-kinematics (slow to import): malformed-input fuzzing of the conversions, the chain helpers
and ``JointSpaceTrajectory`` (part 3), and serialization of ``JointSpaceTrajectory`` (part 4).

Accepted exceptions: ``ValueError`` and ``TypeError``; ``load_serial_chain`` also ``OSError`` for a
path that does not exist. NaN joint angles propagate through forward kinematics (a plain
differentiable function, like the Lie group ops) but must stay in their own rows.

Serialization (what holds, all bit-identical): pickle, copy.deepcopy, torch.save/torch.load with
``weights_only=False``, ``weights_only=True`` inside ``torch.serialization.safe_globals`` listing the
torchspline classes and pytorch-kinematics' SerialChain, Frame, Link, Visual, Joint and Transform3d,
and the state_dict (``spline.delta``, ``spline.base_knots``; the joint-limit buffers are
non-persistent, rebuilt from the chain) into a freshly built trajectory.
"""

from __future__ import annotations

import copy
import io
import math
import pickle

import pytest
import torch

import torchspline as ts

from ..conftest import random_walk_knots
from . import fuzz as F

K = pytest.importorskip("torchspline.kinematics")
pk = pytest.importorskip("pytorch_kinematics")

F64 = torch.float64
CHAIN = K.load_arm6()
SE3 = random_walk_knots("se3", 5, (), F64, torch.Generator().manual_seed(0))[0]  # (5, 4, 4)
Q = 0.4 * torch.randn(7, 6, generator=torch.Generator().manual_seed(1), dtype=F64)
QD = torch.randn(7, 6, generator=torch.Generator().manual_seed(2), dtype=F64)
LOAD_ACCEPT = (ValueError, TypeError, OSError)


def _transform_cases():
    cases = []

    def round_trip(T):
        return K.from_transform3d(K.to_transform3d(T), F.shape_of(T)[:-2])

    def check_rt(args):
        def check(out):
            F.expect_shape(out, F.shape_of(args["T"])[:-2] + (4, 4))

        return check

    def pos_quat(T):
        return K.to_pos_quat(T)

    def check_pq(args):
        def check(out):
            p, q = out
            F.expect_shape(p, F.shape_of(args["T"])[:-2] + (3,))
            F.expect_shape(q, F.shape_of(args["T"])[:-2] + (4,))

        return check

    for entry, fn, checker, extra in (
        (
            "kinematics.to_transform3d/from_transform3d",
            round_trip,
            check_rt,
            [F.work("rotations (5, 3, 3)", SE3[..., :3, :3]), F.bad("(5, 3, 4)", SE3[..., :3, :])],
        ),
        ("kinematics.to_pos_quat", pos_quat, check_pq, [F.bad("rotations (5, 3, 3)", SE3[..., :3, :3])]),
    ):
        muts = F.tensor_mutations(SE3, core=2, nan=F.RAISE, f32=F.WORK, meta=F.EITHER, other_dtypes=F.RAISE, lists=F.RAISE)
        scaled = SE3.clone()
        scaled[..., :3, :3] *= 1.01
        last = SE3.clone()
        last[..., 3, 0] = 0.5
        muts += extra + [
            F.bad("rotation block off SO(3)", scaled),
            F.bad("last row wrong", last),
            F.work("single (4, 4)", SE3[0]),
            F.work("batch (2, 3, 5)", SE3.expand(2, 3, 5, 4, 4)),
        ]
        for m in muts:
            c = F.build_case(entry, f"T={m.label}", fn, {"T": m})
            c.check = checker({"T": m.value})
            cases.append(c)
    # from_transform3d's own arguments
    tf = K.to_transform3d(SE3)
    for label, bs, expect in [
        ("None", None, F.WORK),
        ("(5,)", (5,), F.WORK),
        ("(5, 1)", (5, 1), F.WORK),
        ("torch.Size", torch.Size([5]), F.WORK),
        ("list [5]", [5], F.EITHER),
        ("()", (), F.RAISE),
        ("(2,)", (2,), F.RAISE),
        ("'a'", "a", F.RAISE),
        ("(-5,)", (-5,), F.RAISE),
        ("(2.5,)", (2.5,), F.RAISE),
        ("int 5", 5, F.RAISE),
    ]:
        cases.append(
            F.Case("kinematics.from_transform3d", f"batch_shape={label}", lambda bs=bs: K.from_transform3d(tf, bs), expect)
        )
    for label, v in [("None", None), ("tensor", SE3), ("str", "tf")]:
        cases.append(F.Case("kinematics.from_transform3d", f"tf={label}", lambda v=v: K.from_transform3d(v), F.RAISE))
    # from_pos_quat(pos, quat)
    pos, quat = K.to_pos_quat(SE3)
    base = {"pos": pos.clone(), "quat": quat.clone()}

    def from_pq(pos, quat):
        return K.from_pos_quat(pos, quat)

    muts = {
        "pos": F.tensor_mutations(
            pos, core=1, nan=F.RAISE, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE, empty_batch=F.RAISE
        )
        + [F.same("broadcast (1, 3)", pos[:1].expand(5, 3), pos[:1].expand(5, 3).contiguous())],
        "quat": F.tensor_mutations(
            quat, core=1, nan=F.RAISE, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE, empty_batch=F.RAISE
        )
        + [
            F.bad("zero quaternion", torch.zeros_like(quat)),
            F.same("-q (same rotation)", -quat, quat),
            F.work("unnormalized 3q", 3 * quat),
        ],
    }
    cases += F.single_slot_cases(
        "kinematics.from_pos_quat", from_pq, base, muts, check=lambda slot, m: lambda out: F.expect_shape(out, (5, 4, 4))
    )
    cases += F.combination_cases("kinematics.from_pos_quat", from_pq, base, muts, count=8, seed=9)
    return cases


def _chain_cases():
    cases = []
    chain32 = K.load_arm6(dtype=torch.float32)

    def fk(chain, q):
        return K.forward_kinematics(chain, q)

    def twist(chain, q, qd):
        return K.end_effector_twist(chain, q, qd)

    clean_fk = fk(CHAIN, Q)

    def rows_only(out):
        F.expect_shape(out, (7, 4, 4))
        assert torch.equal(out[1:], clean_fk[1:]), "a NaN/Inf in row 0 changed the other rows"

    q_muts = F.tensor_mutations(Q, core=1, nan=F.WORK, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE)
    for m in q_muts:
        c = F.build_case("kinematics.forward_kinematics", f"q={m.label}", fk, {"q": m}, base={"chain": CHAIN})
        if m.label.endswith("entry"):
            c.check = rows_only
        cases.append(c)
    cases += [
        F.Case("kinematics.forward_kinematics", "q=(7, 5) for 6 joints", lambda: fk(CHAIN, Q[:, :5]), F.RAISE),
        F.Case(
            "kinematics.forward_kinematics",
            "q=single (6,)",
            lambda: fk(CHAIN, Q[0]),
            F.WORK,
            check=lambda out: F.expect_shape(out, (4, 4)),
        ),
        F.Case(
            "kinematics.forward_kinematics",
            "q=batch (2, 7, 6)",
            lambda: fk(CHAIN, Q.expand(2, 7, 6)),
            F.WORK,
            check=lambda out: F.expect_shape(out, (2, 7, 4, 4)),
        ),
        F.Case("kinematics.forward_kinematics", "chain=None", lambda: fk(None, Q), F.RAISE),
        F.Case("kinematics.forward_kinematics", "chain=float32, q=float64", lambda: fk(chain32, Q), F.RAISE),
        F.Case("kinematics.forward_kinematics", "chain=float32, q=float32", lambda: fk(chain32, Q.float()), F.WORK),
    ]
    base = {"chain": CHAIN, "q": Q, "qd": QD}
    muts = {
        "q": F.tensor_mutations(
            Q, core=1, nan=F.WORK, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE, empty_batch=F.RAISE
        ),
        "qd": F.tensor_mutations(
            QD, core=1, nan=F.WORK, f32=F.RAISE, meta=F.RAISE, other_dtypes=F.RAISE, lists=F.RAISE, empty_batch=F.RAISE
        ),
    }
    for slot, ms in muts.items():
        for m in ms:
            c = F.build_case("kinematics.end_effector_twist", f"{slot}={m.label}", twist, {slot: m}, base=base)
            if m.label.endswith("entry"):
                c.finite = False
            cases.append(c)
    cases += F.combination_cases("kinematics.end_effector_twist", twist, base, muts, count=8, seed=10)
    # loading
    urdf = K.ARM6_URDF.read_text()
    for label, call, expect in [
        ("file path", lambda: K.load_serial_chain(K.ARM6_URDF, "tool0"), F.WORK),
        ("str path", lambda: K.load_serial_chain(str(K.ARM6_URDF), "tool0"), F.WORK),
        ("URDF text", lambda: K.load_serial_chain(urdf, "tool0"), F.WORK),
        ("URDF bytes", lambda: K.load_serial_chain(urdf.encode(), "tool0"), F.WORK),
        ("missing file", lambda: K.load_serial_chain("/nonexistent/robot.urdf", "tool0"), F.RAISE),
        ("unknown end link", lambda: K.load_serial_chain(K.ARM6_URDF, "no_such_link"), F.RAISE),
        ("empty robot", lambda: K.load_serial_chain("<robot name='r'></robot>", "tool0"), F.RAISE),
        ("not XML", lambda: K.load_serial_chain("<robot", "tool0"), F.RAISE),
        ("urdf None", lambda: K.load_serial_chain(None, "tool0"), F.RAISE),
        ("float32", lambda: K.load_arm6(dtype=torch.float32), F.WORK),
        ("dtype int64", lambda: K.load_arm6(dtype=torch.int64), F.EITHER),
        ("dtype 'float64' (a str)", lambda: K.load_arm6(dtype="float64"), F.EITHER),
        ("device meta", lambda: K.load_arm6(device="meta"), F.EITHER),
    ]:
        cases.append(
            F.Case(
                "kinematics.load_serial_chain/load_arm6", label, lambda call=call: (call(), None)[1], expect, accept=LOAD_ACCEPT
            )
        )
    return cases


def _trajectory(batch=(), seed=3, trainable=True):
    g = torch.Generator().manual_seed(seed)
    knots = 0.3 * torch.randn(*batch, 10, 6, generator=g, dtype=F64).cumsum(-2)
    spline = ts.RdSpline(knots, order=4, dt=0.5, t0=0.1, trainable=trainable)
    if trainable:
        with torch.no_grad():
            spline.delta.normal_(0, 0.02, generator=g)
    return K.JointSpaceTrajectory(CHAIN, spline)


def _trajectory_cases():
    cases = []
    for batch in ((), (2, 3)):
        traj = _trajectory(batch)
        t = torch.linspace(traj.t0, traj.t_max, 6, dtype=F64)
        entry = f"JointSpaceTrajectory{batch}.evaluate"

        def fn(t, derivatives, traj=traj):
            out = traj.evaluate(t, derivatives)
            return out

        def check_for(args, batch=batch):
            def check(out):
                shape = F.shape_of(args["t"])
                b = tuple(torch.broadcast_shapes(batch, shape[:-1]))
                F.expect_shape(out.pose, (*b, shape[-1], 4, 4), "pose")
                if args["derivatives"] >= 1:
                    F.expect_shape(out.twist, (*b, shape[-1], 6), "twist")

            return check

        t_muts = F.tensor_mutations(
            t,
            core=1,
            nan=F.RAISE,
            f32=F.RAISE,
            meta=F.RAISE,
            other_dtypes=F.RAISE,
            free_last=True,
            lists=F.SAME,
            empty_batch=None,
        )
        F.override(t_muts, extra_trailing_dim=F.WORK if batch == () else F.RAISE)
        t_muts += [
            F.work("M = 0", t[:0]),
            F.bad("outside", t + 100.0),
            F.same(f"per-trajectory {(*batch, 6)}", t.expand(*batch, 6), t),
            F.work(f"query batch {(2, *batch, 6)}", t.expand(2, *batch, 6).contiguous()),
        ]
        muts = {
            "t": t_muts,
            "derivatives": [
                F.work("0", 0),
                F.work("1", 1),
                F.bad("3", 3),
                F.bad("-1", -1),
                F.bad("None", None),
                F.bad("1.0", 1.0),
            ],
        }
        base = {"t": t, "derivatives": 2}
        cases += F.single_slot_cases(entry, fn, base, muts, check=lambda slot, m: check_for({**base, slot: m.value}))
    spline = _trajectory().spline
    for label, call in [
        ("chain=None", lambda: K.JointSpaceTrajectory(None, spline)),
        ("spline=None", lambda: K.JointSpaceTrajectory(CHAIN, None)),
        ("SO3Spline", lambda: K.JointSpaceTrajectory(CHAIN, ts.SO3Spline(random_walk_knots("so3", 6)[0]))),
        ("5 joints", lambda: K.JointSpaceTrajectory(CHAIN, ts.RdSpline(torch.zeros(6, 5, dtype=F64)))),
        ("float32 spline, float64 chain", lambda: K.JointSpaceTrajectory(CHAIN, ts.RdSpline(torch.zeros(6, 6)))),
    ]:
        cases.append(F.Case("JointSpaceTrajectory()", label, call, F.RAISE))
    return cases


def test_transform_conversion_inputs():
    F.assert_clean(F.run_cases(_transform_cases()), "kinematics conversions")


def test_chain_helper_inputs():
    F.assert_clean(F.run_cases(_chain_cases()), "kinematics chains")


def test_joint_space_trajectory_inputs():
    F.assert_clean(F.run_cases(_trajectory_cases()), "JointSpaceTrajectory")


# ---- serialization (part 4) -----------------------------------------------------------------------------
SAFE_GLOBALS = [
    *ts.safe_globals(),
    K.JointSpaceTrajectory,
    pk.chain.SerialChain,
    pk.frame.Frame,
    pk.frame.Link,
    pk.frame.Visual,
    pk.frame.Joint,
    pk.transforms.transform3d.Transform3d,
]


def _traj_outputs(traj):
    t = torch.linspace(traj.t0, traj.t_max, 11, dtype=F64)
    out = traj.evaluate(t, 2)
    with torch.no_grad():
        plain = traj.evaluate(t, 2)
    fields = [
        out.joints.value,
        out.joints.velocity,
        out.joints.acceleration,
        out.pose,
        out.twist,
        out.base_velocity,
        plain.pose,
        plain.twist,
    ]
    return [x.detach() for x in fields]


def _save_load(obj, weights_only):
    buf = io.BytesIO()
    torch.save(obj, buf)
    buf.seek(0)
    if weights_only:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            return torch.load(buf, weights_only=True)
    return torch.load(buf, weights_only=False)


def _state_dict(traj):
    buf = io.BytesIO()
    torch.save(traj.state_dict(), buf)
    buf.seek(0)
    fresh = _trajectory(traj.spline.batch_shape, seed=99, trainable=traj.spline.delta is not None)
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    return fresh


TRAJ_ROUND_TRIPS = {
    "pickle": lambda tr: pickle.loads(pickle.dumps(tr)),
    "copy.deepcopy": copy.deepcopy,
    "torch.save/load(weights_only=False)": lambda tr: _save_load(tr, False),
    "torch.save/load(weights_only=True, safe_globals)": lambda tr: _save_load(tr, True),
    "state_dict -> load_state_dict": _state_dict,
}


@pytest.mark.parametrize("path", list(TRAJ_ROUND_TRIPS))
@pytest.mark.parametrize("state", ["fixed", "pending", "retracted"])
def test_joint_space_trajectory_round_trips(path, state):
    traj = _trajectory((2,), trainable=state != "fixed")
    if state == "retracted":
        traj.spline.retract_()
    before = _traj_outputs(traj)
    loaded = TRAJ_ROUND_TRIPS[path](traj)
    assert isinstance(loaded, K.JointSpaceTrajectory) and loaded is not traj
    assert loaded.joint_names == traj.joint_names and loaded.dof == 6
    assert torch.equal(loaded.position_lower, traj.position_lower) and torch.equal(loaded.velocity_limit, traj.velocity_limit)
    for i, (x, y) in enumerate(zip(before, _traj_outputs(loaded))):
        assert torch.equal(x, y), f"{path}: output {i} not bit-identical (max diff {float((x - y).abs().max()):.3g})"


def test_joint_space_trajectory_weights_only_needs_the_allowlist():
    buf = io.BytesIO()
    torch.save(_trajectory(), buf)
    buf.seek(0)
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        torch.load(buf, weights_only=True)


def test_nan_joint_angles_stay_in_their_row():
    q = Q.clone()
    q[2, 3] = math.nan
    T = K.forward_kinematics(CHAIN, q)
    rows = torch.arange(7) != 2
    assert torch.equal(T[rows], K.forward_kinematics(CHAIN, Q)[rows])
