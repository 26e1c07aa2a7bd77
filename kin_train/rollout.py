"""Batched kinematic rollouts: the public Python entry point for running a policy.

    from kin_train.rollout import rollout
    traj = rollout("kin_train/policies/humanoid27.pt", q_start, goals, steps=150)
    traj.hands[-1]   # (N, 2, 3) final hand positions, world frame

The robot is the policy file's (or `model`'s, for a callable policy: default humanoid27).

All N pairs run at once on the kinematic model; inputs are validated here (the training hot
path skips these checks).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from kin_train import aot
from kin_train.deploy.shield import SafetyShield, ShieldConfig
from kin_train.env import EnvConfig, ReachEnv
from kin_train.model import KinematicModel
from kin_train.policy import Policy, load_policy
from robot import DEFAULT_ROBOT, RobotModel, load_robot

PolicyLike = Callable[[torch.Tensor], torch.Tensor] | str | Path


@dataclass
class Trajectory:
    """Whole trajectories of N rollouts over T steps (index 0 is the start)."""

    q: torch.Tensor  # (T+1, N, n) rad
    hands: torch.Tensor  # (T+1, N, 2, 3) world frame
    goals: torch.Tensor  # (N, 2, 3)
    margin: torch.Tensor  # (T+1, N) ZMP stability margin, m (+ inside)
    collided: torch.Tensor  # (T+1, N) bool
    unstable: torch.Tensor  # (T+1, N) bool: margin below the configured minimum
    reward: torch.Tensor  # (T, N)
    dist: torch.Tensor  # (T+1, N, 2) per-hand distance to its goal, m
    shielded: torch.Tensor  # (T, N) bool: the safety shield shortened or held that step (all
    #                          False without a shield)
    held: torch.Tensor  # (N,) bool: rows the shield holds at the end (sent back to where they
    #                     were, then given zero actions; see kin_train.deploy.shield)

    @property
    def violation(self) -> torch.Tensor:
        """(T+1, N) bool: unstable or in self-collision at that step."""
        return self.collided | self.unstable


class InputError(ValueError):
    """Bad user input (shapes, dtypes, non-finite values, joint limits, goals out of reach)."""


def validate_inputs(q_start, goals, where: str, robot: RobotModel
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Check `q_start (N, n)` and `goals (N, 2, 3)` for `robot`; returns float64 tensors."""
    out = []
    for name, x, shape in (("q_start", q_start, (robot.n,)), ("goals", goals, (2, 3))):
        x = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x)
        if not (x.is_floating_point()):
            raise InputError(f"{where}: {name} must be floating point, got {x.dtype}")
        if x.ndim != 1 + len(shape) or tuple(x.shape[1:]) != shape:
            raise InputError(f"{where}: {name} must have shape (N, {', '.join(map(str, shape))})"
                             f", got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            bad = int((~torch.isfinite(x)).reshape(x.shape[0], -1).any(1).nonzero()[0, 0])
            raise InputError(f"{where}: {name} has NaN or inf (first at row {bad})")
        out.append(x.detach().to(torch.float64))
    q, g = out
    if q.shape[0] != g.shape[0]:
        raise InputError(f"{where}: q_start has {q.shape[0]} rows but goals has {g.shape[0]}")
    if q.shape[0] == 0:
        raise InputError(f"{where}: no rows")
    reach = 1.05 * robot.hand_reach + 0.01  # a generous bound: no hand gets there
    far = g.norm(dim=-1) > reach  # (N, 2)
    if far.any():
        row, hand = (int(v) for v in far.nonzero()[0])
        raise InputError(f"{where}: goals row {row} ({('left', 'right')[hand]} hand) is "
                         f"{float(g[row, hand].norm()):.3g} m from the world origin, beyond "
                         f"the robot's reach ({reach:.2f} m at most)")
    lo = torch.as_tensor(robot.lower) - 1e-6
    hi = torch.as_tensor(robot.upper) + 1e-6
    outside = (q < lo) | (q > hi)
    if outside.any():
        row, col = (int(v) for v in outside.nonzero()[0])
        raise InputError(f"{where}: q_start row {row} joint {robot.controlled[col]} = "
                         f"{q[row, col]:.4f} rad is outside its limits "
                         f"[{robot.lower[col]:.4f}, {robot.upper[col]:.4f}]")
    return q, g


def as_policy(policy: PolicyLike) -> Callable[[torch.Tensor], torch.Tensor]:
    if isinstance(policy, (str, Path)):
        return load_policy(policy)
    if not callable(policy):
        raise InputError("policy must be a callable observation -> action or a checkpoint path")
    return policy


#: A step that moves no joint by more than this (rad) counts as standing still (`until_still`):
#: 0.2 mrad/s at the 0.05-s period. Against 1e-6, one pair's rollout takes a median 38 steps
#: instead of 47, and the final hand errors of 100 single pairs change by 3 µm at most.
STILL = 1e-5


def rollout_ends(q_prev: torch.Tensor, q: torch.Tensor, dist: torch.Tensor,
                 arrived: torch.Tensor, within: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """After a step `q_prev -> q (N, n)` with per-hand distances `dist (N, 2)` (m): the rows
    arrived `(N,)` (before, or both hands within `within` `()`; negative: none arrives) and
    whether the rollout is done `()` (every row still, moving no joint by more than `STILL`,
    or arrived). The same function runs in the compiled policy step (kin_train.aot)."""
    arrived = arrived | (dist.amax(1) <= within)
    return arrived, (((q - q_prev).abs().amax(1) <= STILL) | arrived).all()


@torch.no_grad()
def rollout(
    policy: PolicyLike,
    q_start,
    goals,
    steps: int | None = None,
    config: EnvConfig | None = None,
    model: KinematicModel | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    shield: bool | ShieldConfig = False,
    until_still: bool = False,
    until_within: float | None = None,
) -> Trajectory:
    """Roll N start configurations `q_start (N, n)` towards `goals (N, 2, 3)` for `steps`
    (default: the episode length, 150) with `policy`, all at once. Episodes are not cut short
    by violations: they are recorded so that the whole trajectory can be judged. With
    `shield`, a `kin_train.deploy.shield.SafetyShield` shortens every step that would leave the
    valid set (so a valid start gives a valid path); `Trajectory.shielded` marks those. The
    shield's hold assumes a deterministic, memoryless policy (see kin_train.deploy.shield).
    With `until_still`, the rollout ends early once a step moves no joint of any row by more
    than `STILL` rad: a deterministic, memoryless policy that has stopped would only creep on,
    so the path is the full one less its near-motionless tail (T+1 is at most steps + 1).
    `until_within = d` (m) also counts a row whose hands are both within d of their goals
    as done, and parks it there (its later actions are zero, so a row ends where it would
    end alone, whatever its batch): the rollout ends once every row is still or there (a
    solver stops at that tolerance; see kin_train.solvers)."""
    if until_within is not None and not until_still:
        raise InputError("rollout: until_within needs until_still=True (it adds a way for a "
                         "row to count as done)")
    act = as_policy(policy)
    if model is None:
        robot = act.robot if isinstance(act, Policy) else load_robot(DEFAULT_ROBOT)
        model = KinematicModel(robot, device=device, dtype=dtype)
    elif isinstance(act, Policy) and act.robot.hash != model.robot.hash:
        raise InputError(f"rollout: the policy is for robot {act.robot.name}, the model for "
                         f"{model.robot.name}")
    q, g = validate_inputs(q_start, goals, "rollout", model.robot)
    if isinstance(act, Policy):
        act.to(model.device, model.dtype)
    n = q.shape[0]
    # no resets happen here (set_state puts every env at its start), so there is no reset
    # pool; the step's terminated and truncated flags are not read (violations are judged
    # from the trajectory), so the config keeps them as the Gymnasium env has them and one
    # compiled step (kin_train.aot) serves both
    cfg = replace(config or EnvConfig(), num_envs=n, auto_reset=False, pool_size=0)
    steps = cfg.episode_length if steps is None else int(steps)
    env = ReachEnv(cfg, torch.Generator(model.device).manual_seed(0), model=model)
    safety = None
    if shield:
        shield_cfg = shield if isinstance(shield, ShieldConfig) else ShieldConfig()
        safety = SafetyShield(model, replace(shield_cfg, min_margin=cfg.min_margin),
                              step_bound=model.velocity_limit * model.robot.control_dt)
    obs = env.set_state(q, g)
    state = env.state
    qs, hands, margins, collided = [env.q], [state.hands], [state.margin], [state.collided]
    rewards, shielded = [], []
    held = torch.zeros(n, dtype=torch.bool, device=env.device)  # sent back by the shield
    arrived = torch.zeros(n, dtype=torch.bool, device=env.device)  # parked at until_within
    # one pair: the policy's action and the env's step as one compiled call (kin_train.aot),
    # the same step as the two calls below, which take over where the repulsion acts
    fused = aot.load_policy_step(act.actor, env) if isinstance(act, Policy) else None
    within = torch.tensor(-1.0 if until_within is None else float(until_within),
                          dtype=env.dtype, device=env.device)
    for _ in range(steps):
        q_prev = env.q
        fast = fused(obs, held, arrived, within) if fused is not None else None
        if fast is not None:
            obs, r, info, arrived_after, done_after = fast
        else:
            action = act(obs)
            if safety is not None or until_within is not None:  # rows that stay where they
                # are (a held row's observation is unchanged: it would repeat what sent it back)
                action = action.masked_fill((held | arrived)[:, None], 0.0)
            obs, r, _, _, info = env.step(action)
        hit = info["collided"]
        cut = held  # all False and never changed without a shield
        if safety is not None:
            cut = held.clone()
            correction = safety.correct(q_prev, env.q, env.state)
            if correction is not None:
                rows, q_safe, state_safe, stayed = correction
                r = env.replace_rows(rows, q_safe, state_safe, r)
                obs, hit = env.obs, env.state.collided
                cut[rows] = True
                held |= stayed
                fast = None  # the ends follow the corrected step
        qs.append(env.q)
        hands.append(env.state.hands)
        margins.append(env.state.margin)
        collided.append(hit)
        rewards.append(r)
        shielded.append(cut)
        if until_still:
            if fast is not None:
                arrived, done = arrived_after, done_after
            else:
                arrived, done = rollout_ends(q_prev, env.q,
                                             (env.state.hands - env.goals).norm(dim=-1),
                                             arrived, within)
            if bool(done):
                break
    hands_t = torch.stack(hands)
    margin_t = torch.stack(margins)
    return Trajectory(
        q=torch.stack(qs), hands=hands_t, goals=env.goals, margin=margin_t,
        collided=torch.stack(collided), unstable=margin_t < cfg.min_margin,
        reward=torch.stack(rewards) if rewards else torch.zeros(0, n),
        dist=(hands_t - env.goals[None]).norm(dim=-1),
        shielded=torch.stack(shielded) if shielded else torch.zeros(0, n, dtype=torch.bool),
        held=held,
    )
