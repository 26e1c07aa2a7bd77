"""Run one episode of a policy in the dynamic environment and collect its metrics.

A simulation that diverges (MuJoCo warnings raise dm_control's PhysicsError; non-finite
state) ends the episode and marks it failed; it never propagates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from dm_control.rl.control import PhysicsError

from dyn_test.env import ReachTask, StepRecord

Policy = Callable[[torch.Tensor], torch.Tensor]


@dataclass
class EpisodeResult:
    """Per-step arrays (index 0: the start, after settling; length T+1, shorter after a fall
    or divergence) and the episode's verdicts."""

    q: np.ndarray  # (T+1, n) measured angles of the controlled joints
    q_target: np.ndarray  # (T+1, n)
    hands: np.ndarray  # (T+1, 2, 3)
    goals: np.ndarray  # (2, 3)
    dist: np.ndarray  # (T+1, 2) per-hand distance to its goal, m
    cop: np.ndarray  # (T+1, 2) period-mean centre of pressure, world x-y
    cop_margin: np.ndarray  # (T+1,) m, + inside the support polygon
    unstable: np.ndarray  # (T+1,) bool: margin below the minimum
    collided: np.ndarray  # (T+1,) bool: checked-pair self-contact during the period
    collision_depth: np.ndarray  # (T+1,) m
    collision_pairs: list[tuple[str, str]]  # every checked pair that touched
    base_height: np.ndarray  # (T+1,) m
    base_tilt: np.ndarray  # (T+1,) rad
    slip: np.ndarray  # (T+1, 2) m
    non_sole_floor: np.ndarray  # (T+1,) substep-contacts of non-foot geoms with the floor
    unchecked_overlap: np.ndarray  # (T+1,) m, deepest mesh overlap of an unchecked pair
    unchecked_pairs: list[tuple[str, str]]  # every unchecked pair that overlapped
    qpos: np.ndarray  # (T+1, nq) full MuJoCo state for snapshots and video
    steps_planned: int
    fell: bool
    fall_step: int | None
    diverged: bool
    divergence: str | None
    tolerance: float
    unstable_threshold: float  # the min margin (m) below which a step is unstable
    extra: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.q) - 1

    @property
    def final_error(self) -> np.ndarray:
        """(2,) m; inf when the episode diverged before its first record."""
        return self.dist[-1] if len(self.dist) else np.full(2, np.inf)

    @property
    def reached(self) -> bool:
        return bool(np.all(self.final_error < self.tolerance))

    @property
    def violation(self) -> bool:
        return bool(self.unstable.any() or self.collided.any())

    @property
    def completed(self) -> bool:
        return self.steps == self.steps_planned and not self.diverged

    @property
    def success(self) -> bool:
        """docs/design.md success under dynamics: both hands within tolerance at the end, no step
        unstable or in self-collision, no fall, no divergence, all steps run."""
        return self.completed and not self.fell and self.reached and not self.violation

    @property
    def failure(self) -> str:
        """Why the episode failed ('' on success), the most serious reason first."""
        if self.diverged:
            return "diverged"
        if self.fell:
            return "fell"
        reasons = []
        if self.collided.any():
            reasons.append("self-collision")
        if self.unstable.any():
            reasons.append("unstable")
        if not self.reached:
            reasons.append("not reached")
        return "+".join(reasons)


def run_episode(env, task: ReachTask, policy: Policy, q_start, goals,
                steps: int | None = None, obs_dtype: torch.dtype = torch.float32
                ) -> EpisodeResult:
    """Reset `env` to `q_start (n,)` with `goals (2, 3)` and run `policy` for `steps`
    control steps (default: the task's episode length). Torch runs on one intra-op thread
    meanwhile (one observation at a time: a thread pool only adds latency)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run(env, task, policy, q_start, goals, steps, obs_dtype)
    finally:
        torch.set_num_threads(threads)


def _run(env, task, policy, q_start, goals, steps, obs_dtype) -> EpisodeResult:
    steps = task.cfg.episode_length if steps is None else int(steps)
    task.set_episode(q_start, goals)
    physics = env.physics
    records: list[StepRecord] = []
    qpos: list[np.ndarray] = []
    diverged, message, fell, fall_step = False, None, False, None
    try:
        timestep = env.reset()
        records.append(task.record)
        qpos.append(physics.data.qpos.copy())
        for t in range(steps):
            obs = torch.as_tensor(timestep.observation["observation"], dtype=obs_dtype)[None]
            action = policy(obs)
            action = action.detach().cpu().double().numpy().reshape(-1)
            if not np.all(np.isfinite(action)):
                raise FloatingPointError("the policy returned a non-finite action")
            timestep = env.step(action)
            rec = task.record
            if not (np.all(np.isfinite(rec.q)) and np.all(np.isfinite(rec.hands))):
                raise FloatingPointError("the simulation state became non-finite")
            records.append(rec)
            qpos.append(physics.data.qpos.copy())
            if task.fell(rec):
                fell, fall_step = True, t + 1
                if task.cfg.terminate_on_fall:
                    break
    except (PhysicsError, FloatingPointError) as exc:
        diverged, message = True, str(exc).strip().splitlines()[0][:300]
    return _collect(records, qpos, np.asarray(goals, dtype=float), steps, fell, fall_step,
                    diverged, message, task)


def _collect(records, qpos, goals, steps, fell, fall_step, diverged, message, task
             ) -> EpisodeResult:
    def arr(name, shape=()):
        if not records:
            return np.zeros((0, *shape))
        return np.array([getattr(r, name) for r in records], dtype=float)

    hands = arr("hands", (2, 3))
    pairs = sorted({p for r in records for p in r.collision_pairs})
    return EpisodeResult(
        q=arr("q", (task.n,)), q_target=arr("q_target", (task.n,)), hands=hands, goals=goals,
        dist=np.linalg.norm(hands - goals[None], axis=-1) if len(hands) else np.zeros((0, 2)),
        cop=arr("cop", (2,)), cop_margin=arr("cop_margin"),
        unstable=np.array([task.unstable(r) for r in records], dtype=bool),
        collided=np.array([r.collided for r in records], dtype=bool),
        collision_depth=arr("collision_depth"), collision_pairs=pairs,
        base_height=arr("base_height"), base_tilt=arr("base_tilt"), slip=arr("slip", (2,)),
        non_sole_floor=arr("non_sole_floor"),
        unchecked_overlap=arr("unchecked_overlap"),
        unchecked_pairs=sorted({p for r in records for p in r.unchecked_pairs}),
        qpos=np.array(qpos) if qpos else np.zeros((0, 0)),
        steps_planned=steps, fell=fell, fall_step=fall_step, diverged=diverged,
        divergence=message, tolerance=task.cfg.tolerance,
        unstable_threshold=task.cfg.min_margin,
    )
