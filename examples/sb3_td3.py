"""Train Stable-Baselines3 TD3 (or SAC) on the registered Gymnasium env and report its curve.

    pip install -e '.[sb3]'
    python examples/sb3_td3.py --steps 100000 --out runs/sb3_td3          # TD3 + HER
    python examples/sb3_td3.py --algo sac --no-her --out runs/sb3_sac     # SAC, flat observation

Everything goes through `gym.make`: with HER (the default) the goal-conditioned
`HumanoidMultiIKGoal-v0` (Dict observation, `compute_reward`) and SB3's HerReplayBuffer
('future' goals), without it `HumanoidMultiIK-v0`. Every `--eval-every` steps the
deterministic policy runs on `--eval-pairs` held-out start/goal pairs (a goal file drawn with
`kin_train.goals.generate_goal_set`, seed offset from training draws) through
`gym.make_vec` (SameStep autoreset; each env's first episode counts). Written to `--out`:
`curve.csv` (one row per evaluation; `wall_s` is training wall-clock, evaluations not
counted), `curve.png`, `summary.json` and the SB3 model. `--max-minutes` stops training
early (the last row is then evaluated where it stopped).

Evaluation metrics: success at 1 cm (both hands within 1 cm at the episode's end and no step
unstable or in self-collision), median final hand error against the median start distance
(the mean of both hands), the fraction of episodes ended by a violation.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC, TD3, HerReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

import kin_train.gym_env  # noqa: F401  (registers the ids)
from kin_train.goals import generate_goal_set
from kin_train.gym_env import ENV_ID, GOAL_ENV_ID
from kin_train.observation import obs_slices
from robot import DEFAULT_ROBOT, load_robot

FIELDS = ["steps", "wall_s", "success_1cm", "median_final_error_mm", "median_start_dist_mm",
          "final_over_start", "violation_frac", "mean_length", "train_episodes",
          "train_return", "train_length"]


def evaluate(model, env_id: str, robot: str, q_start: np.ndarray, goals: np.ndarray) -> dict:
    """The deterministic policy on the pairs, one env per pair, through `gym.make_vec`."""
    n, s = len(q_start), obs_slices(q_start.shape[1])
    # judged by the float64 model, as the project's evaluation judges every path
    envs = gym.make_vec(env_id, num_envs=n, robot=robot, autoreset_mode="SameStep",
                        dtype="float64")
    obs, _ = envs.reset(seed=0, options={"q_start": q_start, "goals": goals})
    hands = obs["achieved_goal"] if isinstance(obs, dict) else \
        np.concatenate([obs[:, s["hand_left"]], obs[:, s["hand_right"]]], 1)
    start = np.linalg.norm(goals - hands.reshape(n, 2, 3), axis=-1).mean(-1)
    final = np.full(n, np.nan)
    violated = np.zeros(n, dtype=bool)
    success = np.zeros(n, dtype=bool)
    length = np.zeros(n, dtype=int)
    open_ = np.ones(n, dtype=bool)
    while open_.any():
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, info = envs.step(action)
        length += open_
        ended = (term | trunc) & open_
        if ended.any():
            fi = info["final_info"]
            final[ended] = fi["dist"][ended].mean(-1)
            violated[ended] = term[ended]
            success[ended] = fi["is_success"][ended]
            open_ &= ~ended
    envs.close()
    return {"success_1cm": float(success.mean()),
            "median_final_error_mm": 1000 * float(np.median(final)),
            "median_start_dist_mm": 1000 * float(np.median(start)),
            "final_over_start": float(np.median(final) / np.median(start)),
            "violation_frac": float(violated.mean()), "mean_length": float(length.mean())}


class Curve(BaseCallback):
    """Evaluates every `every` steps (and at the end), keeps the training episodes' stats and
    stops training after `budget_s` of training wall-clock (evaluations not counted)."""

    def __init__(self, every: int, run, out: Path, budget_s: float = 0.0):
        super().__init__()
        self.every, self.run, self.out, self.budget_s = every, run, out, budget_s
        self.episodes: list[tuple[float, int]] = []
        self.rows: list[dict] = []
        self.start = time.perf_counter()
        self.eval_s = 0.0

    def train_s(self) -> float:
        return time.perf_counter() - self.start - self.eval_s

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.episodes.append((info["episode"]["r"], info["episode"]["l"]))
        if self.num_timesteps % self.every == 0:
            self.record()
        return not (self.budget_s and self.train_s() > self.budget_s)

    def record(self) -> None:
        recent = self.episodes[-100:]
        t0 = time.perf_counter()
        metrics = self.run(self.model)
        self.eval_s += time.perf_counter() - t0
        row = {"steps": self.num_timesteps, "wall_s": self.train_s(),
               **metrics, "train_episodes": len(self.episodes),
               "train_return": float(np.mean([r for r, _ in recent])) if recent else np.nan,
               "train_length": float(np.mean([n for _, n in recent])) if recent else np.nan}
        self.rows.append(row)
        with (self.out / "curve.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, FIELDS)
            w.writeheader()
            w.writerows(self.rows)
        print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in row.items()), flush=True)


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["steps"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    a.plot(steps, [100 * r["success_1cm"] for r in rows], "o-", label="success at 1 cm")
    a.plot(steps, [100 * r["violation_frac"] for r in rows], "s-", label="ended by a violation")
    a.set_xlabel("env steps")
    a.set_ylabel("% of held-out episodes")
    a.legend()
    b.plot(steps, [r["median_final_error_mm"] for r in rows], "o-", label="median final error")
    b.axhline(rows[0]["median_start_dist_mm"] / 2, color="0.5", linestyle="--",
              label="half the median start distance")
    b.set_xlabel("env steps")
    b.set_ylabel("mm (mean of both hands)")
    b.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=("td3", "sac"), default="td3")
    parser.add_argument("--her", action=argparse.BooleanOptionalAction, default=True,
                        help="HER on the goal-conditioned env (default) or the flat env")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-pairs", type=int, default=200)
    parser.add_argument("--eval-seed", type=int, default=2026,
                        help="seed of the held-out pairs (offset from training draws)")
    parser.add_argument("--robot", default=DEFAULT_ROBOT)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--max-minutes", type=float, default=0.0,
                        help="stop after this much training wall-clock (0 = no limit)")
    parser.add_argument("--out", type=Path, default=Path("runs/sb3_td3"))
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    env_id = GOAL_ENV_ID if args.her else ENV_ID
    pairs = generate_goal_set(load_robot(args.robot), args.eval_pairs, args.eval_seed)
    env = gym.make(env_id, robot=args.robot)
    n_act = env.action_space.shape[0]
    kwargs = dict(policy="MultiInputPolicy" if args.her else "MlpPolicy", env=env,
                  buffer_size=max(args.steps, 1000), learning_starts=1000, seed=args.seed,
                  verbose=0)
    if args.her:
        kwargs.update(replay_buffer_class=HerReplayBuffer,
                      replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future",
                                                copy_info_dict=True))  # the violation flags
    if args.algo == "td3":
        model = TD3(action_noise=NormalActionNoise(np.zeros(n_act), 0.2 * np.ones(n_act)),
                    **kwargs)
    else:
        model = SAC(**kwargs)
    title = f"SB3 {args.algo.upper()}{' + HER' if args.her else ''} on {env_id} ({args.robot})"

    def run(m):
        return evaluate(m, env_id, args.robot, pairs["q_start"], pairs["goals"])

    curve = Curve(args.eval_every, run, args.out, 60.0 * args.max_minutes)
    curve.model = model
    curve.num_timesteps = 0
    curve.record()  # the untrained policy
    model.learn(total_timesteps=args.steps, callback=curve)
    wall = curve.train_s()
    if curve.rows[-1]["steps"] != model.num_timesteps:
        curve.record()
    model.save(args.out / "model")
    plot(curve.rows, args.out / "curve.png", title)
    summary = {"command": "python examples/sb3_td3.py " + " ".join(argv or sys.argv[1:]),
               "title": title, "train_wall_s": wall, "steps": model.num_timesteps,
               "steps_per_s": model.num_timesteps / wall, "final": curve.rows[-1],
               "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                          f"{args.threads} torch thread(s)",
               "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
