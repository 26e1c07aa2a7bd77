"""Training configuration: typed dataclasses with a docstring per field, and presets as data.

Presets:
- `default` (the dataclass defaults, with 1024 desynchronised environments): the analytic
  policy gradient trainer (`apg`) through short (8-step) differentiable rollouts of the batched
  kinematic model, with a gated actor that can follow the limit-aware damped-least-squares step
  (slowing down on arrival), the momentum-ZMP hinge with a 1.25 cm clearance and an
  acceleration term (so that the policy also keeps its balance under full dynamics), a
  precision term, a 1.5 cm collision clearance, a weight average and a teacher for stalled
  episodes (goal configurations joined by checked straight segments), and from deployment on a
  collision repulsion in the actor (a null-space secondary task, kin_train.avoidance): the
  setting `make train` runs, for every robot.
- `td3`: the DDPG family with the usual improvements (twin critics, target smoothing, delayed
  actor, soft targets, Adam, observation normalisation, hindsight relabelling, many envs).
- `paper`: DDPG with the paper's networks and every setting the paper gives (§3.2.1, §3.2.3,
  Algorithm 1: 700-400 CReLU networks with batch norm and dropout, critic L2 0.01, RMSProp
  1e-4 as TensorFlow 1 computes it, hard target copies every 1000 / 1100 updates, replay
  50,000, minibatch 64, 10,000 episodes of 150 steps, decaying Gaussian noise, one
  environment) and stability judged by the ZMP with its momentum terms (§4, Eq. 10). The
  numbers the paper does not give are chosen, each for a stated reason, in docs/training.md
  ("The paper preset"); kappa is derived (kin_train.env.derived_kappa). Other choices the
  paper leaves open (weight initialisation, batch-norm momentum, dropout's random numbers)
  are torch's, so this is the paper's recipe, not a reproduction of its code.
- `paper_fixed`: `paper` with one change, the quasi-static ZMP judging stability: with the
  momentum ZMP, the paper's white Gaussian exploration noise changes the commanded joint
  velocities every 0.05 s period, and the accelerations alone topple the robot (std 0.1 of the
  velocity limits: 96 % of random episodes violate within 10 steps, against 3 % with the
  quasi-static ZMP), so the faithful preset's episodes end after 1-4 steps and never see a
  reach (docs/training.md, "The paper preset").
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from kin_train.env import EnvConfig


@dataclass
class DDPGConfig:
    """DDPG-family settings (paper values unless a preset overrides them)."""

    actor: str = "paper"
    """Actor network: 'paper' (700-400 CReLU, BN, dropout) or 'mlp'."""
    actor_hidden: tuple[int, ...] = (700, 400)
    """Hidden layer widths of the actor."""
    critic: str = "paper"
    """Critic network: 'paper' (700-400 CReLU, BN, dropout 0.3/0.2) or 'mlp'."""
    critic_hidden: tuple[int, ...] = (700, 400)
    """Hidden layer widths of the critic."""
    optimizer: str = "rmsprop"
    """'rmsprop' (torch's: alpha 0.99, eps 1e-8 outside the root, mean square from 0),
    'rmsprop_tf' (TensorFlow 1's, the paper's code base: decay 0.9, eps 1e-10 inside the root,
    mean square from 1; kin_train.tf_rmsprop) or 'adam'."""
    actor_lr: float = 1e-4
    """Actor learning rate (paper 1e-4)."""
    critic_lr: float = 1e-4
    """Critic learning rate (paper 1e-4)."""
    critic_l2: float = 0.01
    """L2 coefficient on all critic weights, added to the critic loss (paper 0.01)."""
    gamma: float = 0.99
    """Discount factor (the paper does not state it; 0.99 is DDPG's)."""
    buffer_size: int = 50_000
    """Replay buffer capacity in transitions (paper 50,000)."""
    batch_size: int = 64
    """Minibatch size (paper 64)."""
    warmup_steps: int = 65
    """Transitions collected before the first update (at least batch_size; Algorithm 1 line 9,
    R.size() > batch size: 65 for batch 64)."""
    updates_per_step: float = 1.0
    """Gradient updates per vectorised env step (update-to-data ratio x num_envs)."""
    tau: float = 0.0
    """Soft target update rate; 0 selects the paper's hard copies below."""
    actor_target_every: int = 1000
    """Hard copy of the actor into its target every this many updates (paper 1000)."""
    critic_target_every: int = 1100
    """Hard copy of the critic into its target every this many updates (paper 1100)."""
    twin_critics: bool = False
    """TD3: two critics, the target uses their minimum."""
    target_noise: float = 0.0
    """TD3 target policy smoothing: std of the noise added to target actions (0 = off)."""
    target_noise_clip: float = 0.5
    """Clip of the target smoothing noise."""
    policy_delay: int = 1
    """Actor (and soft target) update every this many critic updates (TD3: 2)."""
    noise_std: float = 0.3
    """Initial std of the Gaussian exploration noise on actions in [-1, 1]."""
    noise_decay: float = 0.9995
    """Per-episode multiplicative decay of the exploration std (paper: 'decaying')."""
    noise_min: float = 0.02
    """Floor of the exploration std."""
    obs_norm: bool = False
    """Normalise observations with statistics of valid configurations (fixed at start)."""
    her_ratio: float = 0.0
    """Fraction of sampled transitions relabelled with future achieved hands as goals."""
    her_horizon: int = 20
    """Hindsight goals are taken up to this many steps ahead in the same episode."""
    compile: bool = False
    """torch.compile the actor and critic forward/backward (same maths, faster updates)."""


@dataclass
class APGConfig:
    """Analytic policy gradient through differentiable rollouts of the kinematic model.

    The defaults are the `default` preset's: the recipe `make train` runs, for every robot."""

    hidden: tuple[int, ...] = (256, 256, 256)
    """Hidden layer widths of the MLP actor."""
    reach_features: bool = True
    """Actor input: add the scaled goal - hand errors and their log norms (ReachFeatures)."""
    dls_features: bool = True
    """Actor input: add the damped-least-squares joint step towards the goals (DLSFeatures)."""
    dls_limits: bool = True
    """The DLS input leaves out joints at a limit that its step would push further out."""
    dls_gate: bool = True
    """Gated actor: action = (1 - g) tanh(network) + g clip(k DLS step), g = sigmoid(one more
    network output) (implies the DLS input; see networks.MLPActor)."""
    dls_gate_gain: float = 0.5
    """Gain k in (0, 1] of the gated step clip(k DLS step): 1 lands on the goal in one period
    (an arm at full speed stops dead, which tips the centre of pressure under dynamics);
    below 1 the arrival slows down geometrically."""
    collision_repel: float = 0.01
    """Clearance b (m) of the actor's collision repulsion (0 = off): a secondary task that
    opens every checked box pair to b at the next configuration, in the hands' null space
    first, put ahead of the policy's action (kin_train.avoidance). It acts from deployment on:
    training and validation roll out without it."""
    lr: float = 1e-3
    """Adam learning rate (cosine-decayed to lr_final over `max_updates`)."""
    lr_final: float = 5e-5
    """Learning rate at the end of the run."""
    horizon: int = 8
    """Steps of truncated backpropagation through the rollout per update."""
    grad_clip: float = 1.0
    """Global gradient-norm clip."""
    reach_eps: float = 1e-3
    """Smoothing of the distance loss sqrt(d^2 + eps^2) (m): keeps a unit pull near goals."""
    w_log_reach: float = 0.05
    """Weight of a precision term mean_i log(1 + d_i / log_reach_scale) (0 = off): its pull
    grows towards the goal (w / (d + scale) per m) where the distance term's stays 1."""
    log_reach_scale: float = 0.002
    """Distance scale (m) of the precision term."""
    w_stability: float = 100.0
    """Weight of the stability hinge relu(min_margin + stability_buffer - margin) (per m)."""
    stability_buffer: float = 0.01
    """Extra ZMP margin (m) the smooth penalty asks for beyond the hard minimum."""
    w_collision: float = 100.0
    """Weight of the collision hinge relu(depth + buffer) summed over pairs (per m)."""
    collision_buffer: float = 0.015
    """Clearance (m) the smooth collision penalty asks for between checked boxes; for a pair
    that stands closer, half its clearance in the standing pose (kin_train.apg)."""
    w_dynamic: float = 100.0
    """Weight of the dynamic-ZMP hinge relu(min_margin + dynamic_buffer - margin_dyn) (per m;
    0 = off): the ZMP with its momentum terms along the rollout (kin_train.dynamics)."""
    dynamic_buffer: float = 0.0125
    """Extra dynamic-ZMP margin (m) beyond the hard minimum."""
    w_action: float = 1e-3
    """Weight of the squared action (smoothness)."""
    w_accel: float = 0.1
    """Weight of the squared change of the action between control periods, mean_j (a_j -
    a_prev_j)^2, a joint acceleration (0 = off; a_prev = 0 at an episode's start, which is at
    rest): under dynamics the servos' response to a sudden change of commanded velocity moves
    the centre of pressure beyond the momentum ZMP that the dynamic hinge sees."""
    ema_decay: float = 0.99
    """Keep an exponential moving average of the actor's weights, ema <- d ema + (1 - d)
    actor after every update (0 = off). Validation (validate_every) judges both and keeps the
    better; without validation policy.pt is the live actor."""
    w_teacher: float = 0.1
    """Weight of a teacher term sum_j (a_j - a*_j)^2 on stalled episodes (0 = off): every
    `teacher_every` updates, environments at least `teacher_after` steps into their episode and
    still `teacher_dist` from a goal get a goal configuration joined to their configuration by
    a valid straight segment (kin_train.deploy.fallback.connect), and until the episode ends a* is the
    action along that segment at the velocity limits."""
    teacher_every: int = 8
    """Updates between teacher assignments."""
    teacher_after: int = 30
    """Episode steps before an environment counts as stalled."""
    teacher_dist: float = 0.02
    """Hand error (m) above which a stalled environment gets a teacher."""
    teacher_pool: int = 32768
    """Valid postures in the teacher's pool (kin_train.deploy.fallback.ConfigurationPool)."""
    compile: bool = True
    """torch.compile the kinematic model (faster on CPU after a one-off compile)."""


@dataclass
class TrainConfig:
    """A training run: algorithm, budget, environment and algorithm settings."""

    algo: str = "apg"
    """'apg' (analytic policy gradient) or 'ddpg' (DDPG family, see `ddpg`)."""
    robot: str = "humanoid27"
    """Robot: a name in robot/configs/ (humanoid27, poppy_humanoid, unitree_g1) or a config
    file path."""
    seed: int = 0
    """Seed of every random generator of the run."""
    device: str = "cpu"
    """Torch device."""
    time_budget_s: float = 1500.0
    """Wall-clock budget of the training loop in s (0 = no limit): a safety stop; the
    learning-rate schedule follows `max_updates`."""
    budget_after_warmup: bool = False
    """Start the budget's clock after the first update: its one-off torch.compile takes about
    40 s with a warm compile cache and 280-340 s with an empty one (a fresh machine), so that
    a fresh machine trains as long as a warm one. `max_wall_s` still bounds the whole run."""
    max_wall_s: float = 0.0
    """Hard limit on the training loop's wall-clock in s, warm-up included (0 = no limit)."""
    max_episodes: int = 0
    """Stop after this many finished episodes (0 = no limit)."""
    max_updates: int = 3800
    """Stop after this many gradient updates (0 = no limit); the APG learning-rate schedule's
    horizon, so that the same seed gives the same run on any machine."""
    checkpoint_every: int = 500
    """Write a full resumable checkpoint every this many updates (and at the end)."""
    validate_every: int = 50
    """Validate the policy on held-out pairs every this many updates and ship the best one as
    policy.pt (the last one is policy_last.pt); 0 = off, policy.pt is the last policy."""
    validate_pairs: int = 256
    """Number of held-out validation goal pairs."""
    validate_seed: int = 4242
    """Seed of the validation goal set (the default evaluation set uses 2026)."""
    threads: int = 1
    """torch intra-op threads. 1 is robust on a shared 2-core machine: with 2, every small op
    waits for the slower thread, and another busy process makes training up to 10x slower."""
    env: EnvConfig = field(default_factory=EnvConfig)
    ddpg: DDPGConfig = field(default_factory=DDPGConfig)
    apg: APGConfig = field(default_factory=APGConfig)


#: Presets are overrides of the dataclass defaults, which are the `default` preset's (the
#: analytic policy gradient recipe). The ablation's variants live with experiments/ablation.py.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {
        "env": {"num_envs": 1024, "desync_start": True},
    },
    "td3": {
        "algo": "ddpg",
        "time_budget_s": 1500.0,
        "max_updates": 0,
        "validate_every": 0,
        "checkpoint_every": 5000,
        "env": {"num_envs": 128},
        "ddpg": {
            "actor": "mlp", "actor_hidden": (256, 256), "critic": "mlp",
            "critic_hidden": (256, 256), "optimizer": "adam", "actor_lr": 3e-4,
            "critic_lr": 3e-4, "critic_l2": 0.0, "buffer_size": 300_000, "batch_size": 256,
            "warmup_steps": 5000, "updates_per_step": 1.0, "tau": 0.005, "twin_critics": True,
            "target_noise": 0.2, "policy_delay": 2, "noise_std": 0.2, "noise_decay": 1.0,
            "noise_min": 0.2, "obs_norm": True, "her_ratio": 0.5,
        },
    },
    "paper": {  # each value's source: docs/training.md, "The paper preset"
        "algo": "ddpg",
        "time_budget_s": 0.0,
        "max_updates": 0,
        "max_episodes": 10_000,
        "validate_every": 5000,
        "validate_pairs": 200,
        "checkpoint_every": 2000,
        "env": {"num_envs": 1, "zmp": "momentum"},
        "ddpg": {"optimizer": "rmsprop_tf"},
    },
}
#: `paper` with one change, the quasi-static ZMP (see the module docstring).
PRESETS["paper_fixed"] = {**PRESETS["paper"], "env": {**PRESETS["paper"]["env"], "zmp": "static"}}


def _apply(obj: Any, overrides: dict[str, Any], where: str = "") -> None:
    names = {f.name for f in fields(obj)}
    for key, value in overrides.items():
        if key not in names:
            raise ValueError(f"unknown config field {where}{key!r}")
        current = getattr(obj, key)
        if is_dataclass(current):
            _apply(current, value, f"{where}{key}.")
        else:
            setattr(obj, key, value)


def make_config(preset: str = "default", overrides: dict[str, Any] | None = None) -> TrainConfig:
    """The preset's TrainConfig with dotted-path overrides applied (e.g. {'env': {...}})."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {sorted(PRESETS)}")
    cfg = TrainConfig()
    _apply(cfg, copy.deepcopy(PRESETS[preset]))
    if overrides:
        _apply(cfg, overrides)
    cfg.env.__post_init__()
    return cfg


def to_dict(obj: Any) -> dict[str, Any]:
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = to_dict(v) if is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def from_dict(d: dict[str, Any]) -> TrainConfig:
    cfg = TrainConfig()

    def fill(obj, values):
        for f in fields(obj):
            if f.name not in values:
                continue
            cur = getattr(obj, f.name)
            if is_dataclass(cur):
                fill(cur, values[f.name])
            else:
                v = values[f.name]
                setattr(obj, f.name, tuple(v) if isinstance(cur, tuple) else v)

    fill(cfg, d)
    return cfg
