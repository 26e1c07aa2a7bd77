"""The policy's observation contract (DESIGN.md), shared by kin_train and dyn_test.

Layout (30), in the paper's order:
    [0:13]  joint angles, robot.UPPER_BODY_JOINTS order (rad)
    [13:16] left hand position, world frame (m)
    [16:19] right hand position
    [19:22] left goal
    [22:25] right goal
    [25]    collision flag: 1.0 when any checked link-box pair overlaps, else 0.0
    [26]    stability flag: 1.0 when the ZMP margin is below the minimum (unstable), else 0.0
    [27:30] top of the spine, where both arms attach (m)
"""

from __future__ import annotations

import torch

OBS_LAYOUT_VERSION = 1
OBS_DIM = 30
ACT_DIM = 13
OBS_SLICES: dict[str, slice] = {
    "q": slice(0, 13),
    "hand_left": slice(13, 16),
    "hand_right": slice(16, 19),
    "goal_left": slice(19, 22),
    "goal_right": slice(22, 25),
    "collided": slice(25, 26),
    "unstable": slice(26, 27),
    "spine_top": slice(27, 30),
}


def build_observation(
    q: torch.Tensor,
    hands: torch.Tensor,
    goals: torch.Tensor,
    collided: torch.Tensor,
    unstable: torch.Tensor,
    spine_top: torch.Tensor,
) -> torch.Tensor:
    """Lay out the observation `(N, 30)`.

    q (N, 13) rad; hands, goals (N, 2, 3) world frame (left, right); collided, unstable (N,)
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
    """Inverse of `build_observation` (views into `obs (N, 30)`)."""
    return {k: obs[:, s] for k, s in OBS_SLICES.items()}
