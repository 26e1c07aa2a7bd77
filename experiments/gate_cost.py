"""What the training loss says about opening a gated policy's gate where the policy fails.

    python experiments/gate_cost.py [--checkpoint C] [--goals runs/eval_goals.npz]
                                   [--shifts 0 2 4 8] [--apg.FIELD VALUE ...]

Rolls the policy out on the goal file (150 steps, float32, no shield) and takes the pairs that
fail (a hand more than 1 cm from its goal at the end, or a violation on the path). From their
end states it runs one window of the trainer's loss (`APGTrainer.iterate`: `horizon` steps of
the differentiable rollout, the policy's own training configuration, learning rate 0, no
segment teacher, the momentum ZMP and the previous action restarted at rest, which is where
most failures end) with the gate's logit shifted by each `--shift` (0: the policy as it is;
8: the gate held open, the action is the gated DLS step), and prints every weighted term of
the loss. Where opening the gate lowers the reach term but raises the total, the loss itself
keeps the gate shut: the failure is what the objective asks for, not a missed optimum.
`--apg.w_collision 50` (any APGConfig field, typed as for `kin_train.train`)
prices the same motions under another objective.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from kin_train.apg import APGTrainer
from kin_train.config import APGConfig, make_config
from kin_train.env import EnvConfig
from kin_train.metrics import from_trajectory
from kin_train.model import KinematicModel
from kin_train.policy import default_policy_path, load_policy
from kin_train.rollout import rollout
from kin_train.train import add_config_flags, config_overrides

TERMS = ("reach", "stability", "collision", "dynamic", "accel", "action")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="policy (default: the shipped one)")
    parser.add_argument("--goals", default="runs/eval_goals.npz")
    parser.add_argument("--shifts", type=float, nargs="+", default=[0.0, 2.0, 4.0, 8.0],
                        help="added to the gate's logit (its bias)")
    # --apg.FIELD VALUE, as for kin_train.train: overrides the policy's training configuration
    add_config_flags(parser, APGConfig(), "apg.")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint or str(default_policy_path()))
    if not getattr(policy.actor, "gate", False):
        raise SystemExit("gate_cost: the policy has no gate (dls_gate is off)")
    data = np.load(args.goals)
    traj = rollout(policy, data["q_start"], data["goals"],
                   model=KinematicModel(policy.robot, dtype=torch.float32))
    fail = (~from_trajectory(traj).succeeded(EnvConfig().tolerance)).nonzero().squeeze(1)
    n = fail.numel()
    if n == 0:
        raise SystemExit("gate_cost: the policy fails on no pair of this file")

    apg = {k: tuple(v) if isinstance(v, list) else v for k, v in policy.config["apg"].items()}
    apg.update({"compile": False, "w_teacher": 0.0, "lr": 0.0, "lr_final": 0.0})
    apg.update(config_overrides(args, ("checkpoint", "goals", "shifts")).get("apg", {}))
    print(f"{args.goals}: {n} failures of {traj.goals.shape[0]}; one {apg['horizon']}-step window of the "
          f"training loss from their end states (weighted terms, mean per step and pair)")
    print(f"{'gate shift':>10} {'gate':>6} {'total':>7} " + " ".join(f"{t:>9}" for t in TERMS))
    for shift in args.shifts:
        cfg = make_config("default", {"env": {"num_envs": n, "pool_size": 256,
                                              "desync_start": False}, "apg": apg})
        trainer = APGTrainer(cfg)
        trainer.actor.load_state_dict(policy.actor.state_dict())
        with torch.no_grad():
            trainer.actor.net[-1].bias[-1] += shift
        obs = trainer.env.set_state(traj.q[-1, fail].float(), traj.goals[fail].float())
        trainer.env.t.fill_(cfg.env.episode_length // 2)  # well inside the episode
        if trainer.zmp is not None:
            trainer.zmp.restart(trainer.env.q)
        with torch.no_grad():
            gate = float(trainer.actor.gate_value(obs).median())
        stats = trainer.iterate()[1]
        a = cfg.apg
        weights = {"reach": 1.0, "stability": a.w_stability, "collision": a.w_collision,
                   "dynamic": a.w_dynamic, "accel": a.w_accel, "action": a.w_action}
        print(f"{shift:>10.1f} {gate:>6.3f} {stats['loss']:>7.3f} "
              + " ".join(f"{weights[t] * stats[t]:>9.4f}" for t in TERMS))


if __name__ == "__main__":
    main()
