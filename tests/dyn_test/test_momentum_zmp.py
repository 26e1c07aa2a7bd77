"""The momentum ZMP of kin_train.dynamics against MuJoCo's whole-body momentum balance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from kin_train.dynamics import MomentumZMP
from kin_train.sampling import sample_valid


def _trajectory(model64, seed: int, steps: int = 20) -> torch.Tensor:
    """`(steps + 1, 13)`: from one valid configuration to another with an uneven pace (velocity
    jumps every period, as a policy commands)."""
    g = torch.Generator().manual_seed(seed)
    q, _, _ = sample_valid(model64, 2, g, 0.01)
    pace = np.random.default_rng(seed).uniform(0.0, 1.0, steps)
    s = torch.as_tensor(np.concatenate([[0.0], np.cumsum(pace) / pace.sum()]))
    return q[0] + s[:, None] * (q[1] - q[0])


def _roll(mz: MomentumZMP, traj: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    mz.restart(traj[:1])
    out = [mz.step(traj[k:k + 1]) for k in range(1, len(traj))]
    return (np.array([z[0].detach().numpy() for z, _ in out]),
            np.array([float(m[0]) for _, m in out]))


def test_at_rest_equals_quasi_static(model64):
    q = _trajectory(model64, 0)[:1].repeat(3, 1)
    mz = MomentumZMP(model64, 0.05)
    zmp, margin = _roll(mz, q)
    st = model64(q[:1])
    np.testing.assert_allclose(zmp, st.zmp.numpy().repeat(2, 0), atol=1e-12)
    np.testing.assert_allclose(margin, float(st.margin[0]), atol=1e-12)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_matches_mujoco_momentum_balance(model64, scene, seed):
    """Within about a centimetre of dyn_test's CommandedZMP (MuJoCo's momenta at the exact joint
    velocities; here finite differences over periods of up to about 0.15 rad per joint), where the
    quasi-static ZMP is off by more than ten times as much."""
    from dyn_test.analysis import CommandedZMP

    traj = _trajectory(model64, seed, steps=40)
    ref, _ = CommandedZMP(scene)(traj.numpy())
    ours, _ = _roll(MomentumZMP(model64, 0.05), traj)
    quasi = model64(traj[1:]).zmp.numpy()
    err, err_quasi = np.abs(ours - ref[1:]).max(), np.abs(quasi - ref[1:]).max()
    assert err < 0.015
    assert err_quasi > 10 * err


def test_gradient_matches_finite_differences(model64):
    traj = _trajectory(model64, 4, steps=3)
    mz = MomentumZMP(model64, 0.05)

    def f(q_last: torch.Tensor) -> torch.Tensor:
        mz.restart(traj[:1])
        mz.step(traj[1:2])
        mz.step(traj[2:3])
        return mz.step(q_last[None])[1][0]

    x = traj[3].clone().requires_grad_(True)
    f(x).backward()
    eps = 1e-6
    fd = torch.stack([(f(traj[3] + eps * e) - f(traj[3] - eps * e)) / (2 * eps)
                      for e in torch.eye(13, dtype=torch.float64)])
    torch.testing.assert_close(x.grad, fd, atol=1e-5, rtol=1e-4)


def test_restart_by_mask_leaves_the_others_moving(model64):
    traj = _trajectory(model64, 5, steps=2)
    q = torch.stack([traj, traj], dim=1)  # (T+1, 2, 13): two identical environments
    mz = MomentumZMP(model64, 0.05)
    mz.restart(q[0])
    mz.step(q[1])
    mz.restart(q[1], mask=torch.tensor([True, False]))  # env 0 is at rest at q[1] now
    zmp, _ = mz.step(q[2])
    assert torch.linalg.norm(zmp[0] - zmp[1]) > 1e-4
    fresh = MomentumZMP(model64, 0.05)
    fresh.restart(q[1][:1])
    torch.testing.assert_close(zmp[0], fresh.step(q[2][:1])[0][0])
