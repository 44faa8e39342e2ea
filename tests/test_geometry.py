"""Geometry on R^3 x S^3 against round trips, scipy references and known answers.

All tensors are float64; tolerances are stated per assertion.
"""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

import msgbench.geometry as g

TOL = 1e-9
DT = torch.float64


@st.composite
def poses(draw, n=4):
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen, dtype=DT)
    q = torch.randn(n, 4, generator=gen, dtype=DT)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.cat([p, q], -1)


def rand_pose(n, seed, spread=math.pi):
    gen = torch.Generator().manual_seed(seed)
    rv = torch.randn(n, 3, generator=gen, dtype=DT)
    rv = rv / rv.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=gen, dtype=DT) * spread
    return g.make_pose(torch.randn(n, 3, generator=gen, dtype=DT), g.quat_exp(rv))


def to_scipy(q_wxyz):
    return Rotation.from_quat(g.wxyz_to_xyzw(q_wxyz).numpy())


def assert_same_rotation(a, b, tol=TOL):
    assert float(g.quat_angle(a, b).max()) < tol


# ---------------------------------------------------------------- round trips
@settings(max_examples=50, deadline=None)
@given(poses(), poses())
def test_to_local_to_world_round_trip(pose, frame):
    back = g.to_world(g.to_local(pose, frame), frame)
    assert torch.allclose(back[:, :3], pose[:, :3], atol=TOL)
    assert_same_rotation(back[:, 3:], pose[:, 3:])


@settings(max_examples=50, deadline=None)
@given(poses())
def test_compose_with_inverse_is_identity(pose):
    ident = g.compose(pose, g.inverse(pose))
    assert torch.allclose(ident[:, :3], torch.zeros(4, 3, dtype=DT), atol=TOL)
    assert torch.allclose(ident[:, 3:].abs()[:, 0], torch.ones(4, dtype=DT), atol=TOL)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_exp_log_round_trip(seed):
    gen = torch.Generator().manual_seed(seed)
    rv = torch.randn(8, 3, generator=gen, dtype=DT)
    rv = rv / rv.norm(dim=-1, keepdim=True) * torch.rand(8, 1, generator=gen, dtype=DT) * (math.pi - 1e-6)
    assert torch.allclose(g.quat_log(g.quat_exp(rv)), rv, atol=1e-8)


@settings(max_examples=50, deadline=None)
@given(poses(), poses())
def test_pd_ee_pose_action_round_trip(pose, root):
    action = g.pose_to_ee_action(pose, root, gripper=torch.ones(4, dtype=DT))
    assert action.shape == (4, 7)
    back = g.ee_action_to_pose(action, root)
    assert torch.allclose(back[:, :3], pose[:, :3], atol=1e-8)
    assert_same_rotation(back[:, 3:], pose[:, 3:], tol=1e-7)


@settings(max_examples=30, deadline=None)
@given(poses(), poses())
def test_pose_log_exp_round_trip(base, pose):
    back = g.pose_exp(base, g.pose_log(base, pose))
    assert torch.allclose(back[:, :3], pose[:, :3], atol=TOL)
    assert_same_rotation(back[:, 3:], pose[:, 3:], tol=1e-8)


# ---------------------------------------------------------------- scipy reference
def test_rotation_and_composition_match_scipy():
    a, b = rand_pose(16, 1), rand_pose(16, 2)
    v = torch.randn(16, 3, dtype=DT, generator=torch.Generator().manual_seed(3))
    assert np.allclose(g.quat_rotate(a[:, 3:], v).numpy(), to_scipy(a[:, 3:]).apply(v.numpy()), atol=TOL)
    ab = g.compose(a, b)
    ref_q = to_scipy(a[:, 3:]) * to_scipy(b[:, 3:])
    ref_p = a[:, :3].numpy() + to_scipy(a[:, 3:]).apply(b[:, :3].numpy())
    assert np.allclose(ab[:, :3].numpy(), ref_p, atol=TOL)
    assert np.allclose((to_scipy(ab[:, 3:]).inv() * ref_q).magnitude(), 0, atol=1e-7)


def test_exp_log_match_scipy_body_frame():
    q = rand_pose(16, 4)[:, 3:]
    rv = g.quat_log(q)
    assert np.allclose(rv.numpy(), to_scipy(q).as_rotvec(), atol=1e-9)
    assert np.allclose(to_scipy(g.quat_exp(rv)).as_matrix(), to_scipy(q).as_matrix(), atol=1e-9)


def test_euler_matches_maniskill_intrinsic_xyz():
    # pd_ee_pose builds R = Rx(a) Ry(b) Rz(c): scipy's intrinsic "XYZ".
    root = g.identity_pose(16, dtype=DT)
    pose = rand_pose(16, 5)
    euler = g.pose_to_ee_action(pose, root)[:, 3:6].numpy()
    ref = Rotation.from_euler("XYZ", euler)
    assert np.allclose(ref.as_matrix(), to_scipy(pose[:, 3:]).as_matrix(), atol=1e-9)
    rx, ry, rz = (Rotation.from_euler(ax, euler[:, i:i + 1]) for i, ax in enumerate("xyz"))
    assert np.allclose((rx * ry * rz).as_matrix(), ref.as_matrix(), atol=1e-9)


def test_interpolate_matches_scipy_slerp():
    a, b = rand_pose(1, 6), rand_pose(1, 7)
    ts = torch.linspace(0, 1, 11, dtype=DT)
    out = g.interpolate(a.expand(11, 7), b.expand(11, 7), ts)
    ref = Slerp([0, 1], Rotation.concatenate([to_scipy(a[:, 3:]), to_scipy(b[:, 3:])]))(ts.numpy())
    assert np.allclose((to_scipy(out[:, 3:]).inv() * ref).magnitude(), 0, atol=1e-7)
    assert np.allclose(out[:, :3].numpy(), ((1 - ts)[:, None] * a[:, :3] + ts[:, None] * b[:, :3]).numpy())
    assert torch.allclose(out[0], a[0], atol=TOL)
    assert_same_rotation(out[-1:, 3:], b[:, 3:])


def test_interpolate_takes_the_short_arc_for_negated_quaternion():
    a = rand_pose(1, 8)
    b = a.clone()
    b[:, 3:] = -g.quat_mul(a[:, 3:], g.quat_exp(torch.tensor([[0.2, 0, 0]], dtype=DT)))
    mid = g.interpolate(a, b, 0.5)
    assert abs(float(g.quat_angle(a[:, 3:], mid[:, 3:])) - 0.1) < 1e-9


# ---------------------------------------------------------------- velocities and variances
def test_velocity_frame_change_rotates_linear_part_only():
    frame = rand_pose(8, 9)
    v = torch.randn(8, 7, dtype=DT, generator=torch.Generator().manual_seed(10))  # + gripper
    w = g.velocity_to_world(v, frame)
    R = to_scipy(frame[:, 3:])
    assert np.allclose(w[:, :3].numpy(), R.apply(v[:, :3].numpy()), atol=TOL)
    assert torch.equal(w[:, 3:], v[:, 3:])
    assert torch.allclose(g.velocity_to_local(w, frame), v, atol=TOL)


def test_velocity_transform_matches_finite_difference_of_to_world():
    # Moving a local pose with (v, omega) for dt equals moving its world image with the world velocity.
    frame, local = rand_pose(4, 11), rand_pose(4, 12)
    v = torch.randn(4, 6, dtype=DT, generator=torch.Generator().manual_seed(13))
    dt = 1e-6
    moved = g.to_world(g.pose_exp(local, dt * v), frame)
    fd = g.pose_log(g.to_world(local, frame), moved) / dt
    assert torch.allclose(fd, g.velocity_to_world(v, frame), atol=1e-5)


def test_variance_to_world_is_diagonal_of_rotated_covariance():
    frame = rand_pose(8, 14)
    var = torch.rand(8, 6, dtype=DT, generator=torch.Generator().manual_seed(15)) + 0.1
    out = g.variance_to_world(var, frame)
    R = torch.from_numpy(to_scipy(frame[:, 3:]).as_matrix())
    cov = R @ torch.diag_embed(var[:, :3]) @ R.transpose(-1, -2)
    assert torch.allclose(out[:, :3], torch.diagonal(cov, dim1=-2, dim2=-1), atol=TOL)
    assert torch.equal(out[:, 3:], var[:, 3:])
    # isotropic variances are frame-invariant
    iso = torch.full((8, 6), 0.3, dtype=DT)
    assert torch.allclose(g.variance_to_world(iso, frame), iso, atol=TOL)
    assert torch.allclose(g.logvar_to_world(var.log(), frame), out.log(), atol=TOL)


# ---------------------------------------------------------------- weighted mean
def karcher_reference(rots: Rotation, w: np.ndarray, iters=100) -> Rotation:
    """Weighted Karcher mean built from scipy operations alone."""
    mean = rots[int(np.argmax(w))]
    for _ in range(iters):
        delta = (mean.inv() * rots).as_rotvec()
        step = (w[:, None] * delta).sum(0) / w.sum()
        mean = mean * Rotation.from_rotvec(step)
    return mean


def test_mean_matches_karcher_reference_large_spread():
    poses = rand_pose(7, 16, spread=1.5)
    w = torch.rand(7, dtype=DT, generator=torch.Generator().manual_seed(17)) + 0.1
    m = g.weighted_pose_mean(poses, w, iters=100)
    ref = karcher_reference(to_scipy(poses[:, 3:]), w.numpy())
    assert (to_scipy(m[3:]).inv() * ref).magnitude() < 1e-8
    assert torch.allclose(m[:3], (w[:, None] * poses[:, :3]).sum(0) / w.sum(), atol=TOL)


def test_mean_agrees_with_scipy_chordal_mean_for_small_spread():
    center = rand_pose(1, 18)
    noise = g.quat_exp(0.05 * torch.randn(9, 3, dtype=DT, generator=torch.Generator().manual_seed(19)))
    q = g.quat_mul(center[:, 3:], noise)
    poses = g.make_pose(torch.zeros(9, 3, dtype=DT), q)
    m = g.weighted_pose_mean(poses, torch.ones(9, dtype=DT))
    chordal = to_scipy(q).mean()
    assert (to_scipy(m[3:]).inv() * chordal).magnitude() < 1e-4  # agree to O(spread^3)


def _grouped(w):
    return torch.stack([w, w.flip(-1)], -1)  # different position and rotation weights


@pytest.mark.parametrize("kind", ["scalar", "grouped", "rotation_per_axis"])
def test_mean_is_equivariant_to_a_frame_change(kind):
    poses = rand_pose(6, 20, spread=1.0)
    w = torch.rand(6, dtype=DT, generator=torch.Generator().manual_seed(21)) + 0.1
    if kind == "scalar":
        weights = w
    elif kind == "grouped":
        weights = _grouped(w)
    else:
        # x, y, z share one weight; rotation axes differ. Body-frame rotation tangents are
        # untouched by a left frame change, so this too commutes.
        weights = torch.cat([w[:, None].expand(6, 3), torch.rand(6, 3, dtype=DT) + 0.1], -1)
    frame = rand_pose(1, 22)[0]
    moved = g.weighted_pose_mean(g.to_world(poses, frame), weights, iters=100)
    ref = g.to_world(g.weighted_pose_mean(poses, weights, iters=100), frame)
    assert torch.allclose(moved[:3], ref[:3], atol=1e-9)
    assert_same_rotation(moved[3:], ref[3:], tol=1e-8)


def test_mean_with_per_axis_position_weights_is_not_equivariant():
    poses = rand_pose(4, 23)
    weights = torch.ones(4, 6, dtype=DT)
    weights[0, 0] = 10.0  # x of pose 0 dominates: x is not a frame-invariant axis
    frame = rand_pose(1, 24)[0]
    moved = g.weighted_pose_mean(g.to_world(poses, frame), weights)
    ref = g.to_world(g.weighted_pose_mean(poses, weights), frame)
    assert float((moved[:3] - ref[:3]).abs().max()) > 1e-3


def test_mean_edge_cases():
    a = rand_pose(1, 25)
    same = a.expand(5, 7).clone()
    same[1::2, 3:] *= -1  # q and -q are the same rotation
    m = g.weighted_pose_mean(same, torch.ones(5, dtype=DT))
    assert torch.allclose(m[:3], a[0, :3], atol=TOL)
    assert_same_rotation(m[None, 3:], a[:, 3:])
    # a zero weight ignores that pose entirely
    b = rand_pose(2, 26)
    m0 = g.weighted_pose_mean(b, torch.tensor([1.0, 0.0], dtype=DT))
    assert torch.allclose(m0[:3], b[0, :3], atol=TOL)
    assert_same_rotation(m0[None, 3:], b[:1, 3:])
    # two rotations of +-(pi/2 - eps) about x average to the identity, per axis weights too
    rots = g.quat_exp(torch.tensor([[1.5, 0, 0], [-1.5, 0, 0]], dtype=DT))
    two = g.make_pose(torch.zeros(2, 3, dtype=DT), rots)
    m2 = g.weighted_pose_mean(two, torch.ones(2, 6, dtype=DT))
    assert_same_rotation(m2[None, 3:], torch.tensor([[1.0, 0, 0, 0]], dtype=DT))


def test_mean_batched_and_grouped_shapes():
    poses = rand_pose(3 * 5, 27).reshape(3, 5, 7)
    for w in (torch.ones(3, 5), torch.ones(3, 5, 2), torch.ones(3, 5, 6)):
        assert g.weighted_pose_mean(poses, w.to(DT)).shape == (3, 7)
    with pytest.raises(ValueError, match="weights must have shape"):
        g.weighted_pose_mean(poses, torch.ones(3, 4, dtype=DT))
    with pytest.raises(ValueError, match="positive total"):
        g.weighted_pose_mean(poses, torch.zeros(3, 5, dtype=DT))
    with pytest.raises(ValueError, match="non-negative"):
        g.weighted_pose_mean(poses, -torch.ones(3, 5, dtype=DT))


# ---------------------------------------------------------------- edge cases and errors
def test_log_near_pi_and_sign_invariance():
    for angle in (math.pi - 1e-7, math.pi):
        rv = torch.tensor([[0.0, 0.0, angle]], dtype=DT)
        q = g.quat_exp(rv)
        assert abs(float(g.quat_log(q).norm()) - angle) < 1e-6
        assert abs(float(g.quat_log(-q).norm()) - angle) < 1e-6
    q = rand_pose(8, 28)[:, 3:]
    assert torch.allclose(g.quat_log(q), g.quat_log(-q), atol=TOL)


def test_gradients_are_finite_at_identity_and_near_pi():
    for angle in (0.0, 1e-9, math.pi - 1e-4):
        rv = torch.tensor([[angle, 0.0, 0.0]], dtype=DT, requires_grad=True)
        g.quat_log(g.quat_exp(rv)).sum().backward()
        assert torch.isfinite(rv.grad).all()
    pose = rand_pose(2, 29).requires_grad_(True)
    frame = rand_pose(2, 30)
    g.to_local(pose, frame).sum().backward()
    assert torch.isfinite(pose.grad).all()


def test_non_unit_quaternions_are_normalised_and_zero_is_rejected():
    pose = torch.tensor([[1.0, 2.0, 3.0, 2.0, 0.0, 0.0, 0.0]], dtype=DT)
    out = g.compose(pose, g.identity_pose(1, dtype=DT))
    assert torch.allclose(out[:, 3:], torch.tensor([[1.0, 0, 0, 0]], dtype=DT))
    with pytest.raises(ValueError, match="zero quaternion"):
        g.compose(torch.zeros(1, 7, dtype=DT), pose)


@pytest.mark.parametrize(
    "bad, match",
    [(torch.zeros(3, 6), "shape"), (torch.zeros(()), "shape"), (np.zeros((1, 7)), "torch tensor")],
)
def test_shape_and_type_errors_are_clear(bad, match):
    with pytest.raises((ValueError, TypeError), match=match):
        g.to_local(bad, g.identity_pose(1))
