"""Time of one DDPG update of the paper's networks at batch 64 (eager vs torch.compile).

    python benchmarks/bench_ddpg_update.py [--threads 1] [--updates 200] [--eager-only]

One update = target actor + target critic forward, critic forward/backward/RMSProp step with
L2, actor forward/backward through the critic and its step (paper §3.2). Also estimates the
paper preset's time per 100 episodes (150 steps each, one update per step) from the measured
update and env-step times.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from kin_train.config import make_config
from kin_train.ddpg import DDPGTrainer


def measure(compile: bool, updates: int) -> dict:
    cfg = make_config("paper", {"ddpg": {"compile": compile}, "env": {"pool_size": 4096}})
    tr = DDPGTrainer(cfg)
    while tr.buffer.size < 256:
        tr.buffer.add(*_fake_step(tr))
    for _ in range(20):
        tr.update()
    times = []
    for _ in range(updates):
        t = time.perf_counter()
        tr.update()
        times.append(time.perf_counter() - t)
    env_times = []
    for _ in range(50):
        t = time.perf_counter()
        with torch.no_grad():
            obs = tr.env.obs
            tr.env.step(tr.act(obs))
        env_times.append(time.perf_counter() - t)
    return {"update_ms_median": 1e3 * statistics.median(times),
            "env_step_and_act_ms_median": 1e3 * statistics.median(env_times)}


def _fake_step(tr):
    obs = tr.env.obs
    a = tr.act(obs)
    nxt, r, term, trunc, info = tr.env.step(a)
    return obs, a, r, info["final_obs"], term, tr.episode_id


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--updates", type=int, default=200)
    parser.add_argument("--eager-only", action="store_true",
                        help="leave out the compiled networks (their compile takes minutes)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = {}
    for compile in (False,) if args.eager_only else (False, True):
        r = measure(compile, args.updates)
        r["per_100_episodes_min"] = (r["update_ms_median"] + r["env_step_and_act_ms_median"]) \
            * 150 * 100 / 60e3
        out["compiled" if compile else "eager"] = r
        print(("compiled" if compile else "eager"), r, flush=True)
    if "compiled" in out:
        out["speedup"] = out["eager"]["update_ms_median"] / out["compiled"]["update_ms_median"]
    out["per_10000_episodes_h"] = out["eager"]["per_100_episodes_min"] * 100 / 60
    out["threads"] = args.threads
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
