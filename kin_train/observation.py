"""The policy's observation contract (docs/design.md), shared by kin_train and dyn_test.

Layout (n + 17 for n controlled joints: 30 for the paper's 13), in the paper's order:
    [0:n]        joint angles, in the robot's controlled-joint order (rad)
    [n:n+3]      left hand position, world frame (m)
    [n+3:n+6]    right hand position
    [n+6:n+9]    left goal
    [n+9:n+12]   right goal
    [n+12]       collision flag: 1.0 when any checked link-box pair overlaps, else 0.0
    [n+13]       stability flag: 1.0 when the ZMP margin is below the minimum (unstable), else 0.0
    [n+14:n+17]  the spine point, where both arms attach (m)
"""

from __future__ import annotations

import torch

OBS_LAYOUT_VERSION = 1
#: Entries of the observation besides the joint angles.
EXTRA_DIM = 17


def obs_dim(n_joints: int) -> int:
    """Observation size for `n_joints` controlled joints."""
    return n_joints + EXTRA_DIM


def obs_slices(n_joints: int) -> dict[str, slice]:
    """Named slices of the observation of a robot with `n_joints` controlled joints."""
    n = n_joints
    return {"q": slice(0, n), "hand_left": slice(n, n + 3), "hand_right": slice(n + 3, n + 6),
            "goal_left": slice(n + 6, n + 9), "goal_right": slice(n + 9, n + 12),
            "collided": slice(n + 12, n + 13), "unstable": slice(n + 13, n + 14),
            "spine_top": slice(n + 14, n + 17)}


def joints_of(obs: torch.Tensor) -> int:
    """The number of controlled joints that observations `(N, n + 17)` describe."""
    return obs.shape[-1] - EXTRA_DIM


def build_observation(
    q: torch.Tensor,
    hands: torch.Tensor,
    goals: torch.Tensor,
    collided: torch.Tensor,
    unstable: torch.Tensor,
    spine_top: torch.Tensor,
) -> torch.Tensor:
    """Lay out the observation `(N, n + 17)`.

    q (N, n) rad; hands, goals (N, 2, 3) world frame (left, right); collided, unstable (N,)
    bool or float; spine_top (N, 3) world frame.
    """
    n = q.shape[0]
    return torch.cat(
        [
            q,
            hands.reshape(n, 6),
            goals.reshape(n, 6),
            collided.to(q.dtype).reshape(n, 1),
            unstable.to(q.dtype).reshape(n, 1),
            spine_top,
        ],
        dim=-1,
    )


def split_observation(obs: torch.Tensor) -> dict[str, torch.Tensor]:
    """Inverse of `build_observation` (views into `obs (N, n + 17)`)."""
    return {k: obs[:, s] for k, s in obs_slices(joints_of(obs)).items()}


def hand_errors(obs: torch.Tensor) -> torch.Tensor:
    """goal - hand `(N, 6)` (left xyz, right xyz) from observations `(N, n + 17)`."""
    n = joints_of(obs)
    return obs[:, n + 6:n + 12] - obs[:, n:n + 6]
