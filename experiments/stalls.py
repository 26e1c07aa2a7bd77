"""Where a policy's failures end: at joint limits, near the constraints, or simply stopped.

    python experiments/stalls.py [--checkpoint C] [--goals runs/eval_goals.npz] [--steps 60]

Rolls the policy out on the goal file (150 steps, float32, no shield), takes the pairs that end
with a hand more than 1 cm from its goal, and reports for them: how many end with a joint
pressed against a limit, how many end within 2.5 cm ZMP margin or 1.5 cm box clearance (the
policy's hinges ask for 2 cm and 1 cm), the policy's last action, and how many `--steps`
steps of following the clipped limit-aware DLS step from the policy's end state
(`DLSFeatures(limits=True)`, the env's clamped integration) bring both hands within 1 cm with
every one of those steps valid. That last count says how many failures are not a geometric
dead end but a policy that stops where a local controller would finish; of those, how many
pass within the hinges' clearances (2 cm box clearance, ZMP margin 2 cm) on the way. For a
gated actor it also prints its gate g at the failures' end states. Then the ZMP margin at the
failures' end states, and, for goal files that keep the configuration each pair's goals were
generated from (`q_goal`), the failure rate by that configuration's ZMP margin: whether the
failures are the goals that need a lean.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from kin_train.env import EnvConfig, ReachEnv
from kin_train.metrics import from_trajectory
from kin_train.model import KinematicModel
from kin_train.networks import DLSFeatures
from kin_train.policy import default_policy_path, load_policy
from kin_train.rollout import rollout
from robot import load_robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="policy (default: the shipped one)")
    parser.add_argument("--goals", default="runs/eval_goals.npz")
    parser.add_argument("--steps", type=int, default=60, help="steps of following the DLS step")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = EnvConfig()
    data = np.load(args.goals)
    model = KinematicModel(load_robot("humanoid27"), dtype=torch.float32)
    policy = load_policy(args.checkpoint or str(default_policy_path()))
    traj = rollout(policy, data["q_start"], data["goals"], model=model)
    end_dist = traj.dist[-1].amax(-1)
    fail = (~from_trajectory(traj).succeeded(cfg.tolerance)).nonzero().squeeze(1)
    q, goals = traj.q[-1, fail].float(), traj.goals[fail].float()
    n = fail.numel()

    state = model(q)
    at_limit = ((q - model.lower < 1e-3) | (model.upper - q < 1e-3)).any(-1)
    near_zmp = state.margin < 0.025
    near_box = -state.pair_depth.amax(-1) < 0.015
    last_action = (traj.q[-1, fail] - traj.q[-2, fail]).abs().div(
        model.velocity_limit * cfg.dt).amax(-1)  # |a|_inf of the last step

    env = ReachEnv(EnvConfig(num_envs=n, pool_size=64, auto_reset=False))
    hint = DLSFeatures(model.robot, limits=True)
    ok = torch.ones(n, dtype=torch.bool)
    obs = env.set_state(q, goals)
    gate = None
    if getattr(policy.actor, "gate", False):
        with torch.no_grad():
            gate = policy.actor.gate_value(obs)
    close = torch.zeros(n, dtype=torch.bool)  # within the hinges' clearances on the DLS path
    for _ in range(args.steps):
        with torch.no_grad():
            obs, _, _, _, info = env.step(hint(obs).clamp(-1.0, 1.0))
        ok &= ~(info["collided"] | info["unstable"])
        close |= (env.state.pair_depth.amax(-1) > -0.02) | (env.state.margin < cfg.min_margin + 0.01)
    finished = (info["dist"].amax(-1) < cfg.tolerance) & ok

    print(f"{args.goals}: {len(end_dist)} pairs, {n} failures (end > 1 cm or a violation)")
    print(f"  far (> 2 cm)                 {int((end_dist[fail] > 0.02).sum())}")
    print(f"  a joint at a limit           {int(at_limit.sum())}")
    print(f"  ZMP margin < 2.5 cm          {int(near_zmp.sum())}")
    print(f"  box clearance < 1.5 cm       {int(near_box.sum())}")
    print(f"  last action |a|_inf < 0.05   {int((last_action < 0.05).sum())}")
    print(f"  finished by {args.steps} DLS steps (within 1 cm, every step valid): "
          f"{int(finished.sum())}, {int((finished & close).sum())} of them within 2 cm box "
          "clearance or 2 cm ZMP margin on the way")
    if gate is not None:
        print(f"  gate g at the end states: median {float(gate.median()):.3f}, "
              f"{int((gate > 0.5).sum())} open (> 0.5); on the finishable ones median "
              f"{float(gate[finished].median()) if finished.any() else float('nan'):.3f}")
    q10, q50, q90 = np.percentile(state.margin.numpy() * 1e3, [10, 50, 90])
    print(f"  ZMP margin at the end states (mm): 10th / 50th / 90th percentile "
          f"{q10:.1f} / {q50:.1f} / {q90:.1f}")
    if "q_goal" in data.files:  # the configuration each pair's goals were generated from
        margin = model(torch.as_tensor(data["q_goal"], dtype=torch.float32)).margin.numpy()
        failed = np.zeros(len(end_dist), dtype=bool)
        failed[fail.numpy()] = True
        print("  failure rate by the ZMP margin of the goals' generating configuration:")
        edges = [0.0, 0.015, 0.02, 0.025, 0.03, np.inf]
        for lo, hi in zip(edges[:-1], edges[1:]):
            rows = (margin >= lo) & (margin < hi)
            if rows.any():
                print(f"    {lo * 1e3:4.0f} to {hi * 1e3:4.0f} mm: {int(failed[rows].sum()):3d} of "
                      f"{int(rows.sum()):4d} fail ({failed[rows].mean():.1%})")


if __name__ == "__main__":
    main()
