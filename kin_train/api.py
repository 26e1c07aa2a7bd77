"""The public contract of `kin_train`: what a user, and `dyn_test`, may rely on.

Policy files (load, act), the observation and reward definitions, the batched kinematic model
and its momentum ZMP, goal files and batched rollouts. `dyn_test` imports `kin_train` only
through this module (a test enforces it), so the training code behind it can change freely.
"""

from __future__ import annotations

from kin_train.dynamics import MomentumZMP
from kin_train.env import EnvConfig, resolve_kappa, reward_terms
from kin_train.goals import generate_goal_set, load_goal_file, save_goal_file
from kin_train.model import KinematicModel, KinematicState, polygon_margin
from kin_train.observation import build_observation, obs_dim, obs_slices, split_observation
from kin_train.outputs import OutputError, prepare_prefix, replace_together
from kin_train.policy import (
    CheckpointError,
    Policy,
    atomic_write_bytes,
    atomic_write_json,
    default_policy_path,
    json_bytes,
    load_policy,
)
from kin_train.rollout import InputError, Trajectory, rollout

__all__ = [
    "CheckpointError", "EnvConfig", "InputError", "KinematicModel", "KinematicState",
    "MomentumZMP", "OutputError", "Policy", "Trajectory", "atomic_write_bytes", "atomic_write_json",
    "build_observation", "default_policy_path", "generate_goal_set", "json_bytes",
    "load_goal_file", "load_policy", "obs_dim", "obs_slices", "polygon_margin", "prepare_prefix",
    "replace_together", "resolve_kappa", "reward_terms", "rollout", "save_goal_file", "split_observation",
]
