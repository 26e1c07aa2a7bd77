"""Seeds (and sweeps) of a training preset as trials of one function, through Ray Tune.

    pip install -e '.[ray]'
    python experiments/tune.py --preset paper --seeds 3 --run-dir runs/tune_paper \
        --max_episodes 1000                                  # 3 seeds, one trial per core
    python experiments/tune.py --preset paper --seeds 3 --run-dir runs/tune_paper   # again:
        # finished trials are kept, unfinished ones resume from their checkpoints
    python experiments/tune.py ... --address auto            # on a Ray cluster (ray start --head)

Every flag the training CLI takes (`python -m kin_train.train --help-all`) is passed on to
each trial's configuration (`--max_episodes 1000`, `--env.zmp static`, ...); `--seeds N` runs
seeds 0..N-1 (`--seed-list 3 7` picks them). Trial k trains with `kin_train.train.train` into
RUN_DIR/seed_<k>/ (a normal run folder: config.json, checkpoint.pt, episodes.csv, ...) in
pieces of `--report-every` updates; after each piece it reports its metrics to Tune and the
folder as its checkpoint. A trial that crashes is retried (`--max-failures`) from its last
checkpoint: on the same machine from its folder, on a cluster from the checkpoint Tune kept in
RUN_DIR/tune/. A resumed DDPG run continues exactly as an uninterrupted one would
(tests/kin_train/test_paper_preset.py), so the pieces change nothing. At the end the paper's
Fig. 4 and Fig. 5 over the seeds (mean and 95% band, kin_train.plots.plot_seeds) go into
RUN_DIR, with RUN_DIR/seeds.json (each trial's last metrics).

One trial per CPU core by default (`--cpus-per-trial 1`, torch on one thread); `--max-concurrent`
caps how many run at once (on a shared machine, 1).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from kin_train.config import PRESETS, make_config, to_dict  # noqa: E402
from kin_train.train import CLI_ARGS, add_config_flags, config_overrides  # noqa: E402

RUN_FILES = ("config.json", "checkpoint.pt", "episodes.csv", "updates.csv", "validation.csv",
             "summary.json", "policy.pt", "policy_last.pt")


def _done(cfg, summary: dict) -> bool:
    """Whether the run's own stopping rules (not the piece's cap) ended it."""
    return bool((cfg.max_episodes and summary["episodes"] >= cfg.max_episodes)
                or (cfg.max_updates and summary["updates"] >= cfg.max_updates)
                or (cfg.time_budget_s and summary["budget_s"] >= cfg.time_budget_s)
                or (cfg.max_wall_s and summary["wall_clock_s"] >= cfg.max_wall_s))


def recent_metrics(run_dir: Path, last: int = 100) -> dict:
    """Metrics of the last `last` training episodes and the last validation of a run folder."""
    import csv

    with open(run_dir / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))[-last:]
    out: dict = {}
    if rows:
        worse = sorted(max(float(r["err_left_mm"]), float(r["err_right_mm"])) for r in rows)
        out = {"return_mean": sum(float(r["return"]) for r in rows) / len(rows),
               "avg_reward_mean": sum(float(r["avg_reward"]) for r in rows) / len(rows),
               "success": sum(r["success"] == "True" for r in rows) / len(rows),
               "terminated": sum(r["terminated"] == "True" for r in rows) / len(rows),
               "median_error_mm": worse[len(worse) // 2],
               "length_mean": sum(int(r["length"]) for r in rows) / len(rows)}
    val = run_dir / "validation.csv"
    if val.is_file():
        with open(val, newline="") as f:
            vrows = list(csv.DictReader(f))
        if vrows:
            out.update({f"val_{k}": float(v) for k, v in vrows[-1].items()
                        if k not in ("weights",)})
    return out


def trial(config: dict) -> None:
    """One Tune trial: train `config['preset']` with `config['overrides']` and seed
    `config['seed']` into `config['run_root']/seed_<seed>`, in pieces, reporting after each."""
    import tempfile

    import torch
    from ray import tune

    from kin_train.train import train

    run_dir = Path(config["run_root"]) / f"seed_{config['seed']}"
    overrides = {**config["overrides"], "seed": config["seed"]}
    cfg = make_config(config["preset"], overrides)
    restored = tune.get_checkpoint()
    if restored is not None and not (run_dir / "checkpoint.pt").is_file():
        with restored.as_directory() as d:  # a retry on another node: the kept checkpoint
            run_dir.mkdir(parents=True, exist_ok=True)
            for name in RUN_FILES:
                if (Path(d) / name).is_file():
                    shutil.copy2(Path(d) / name, run_dir / name)
    torch.set_num_threads(cfg.threads)
    piece = int(config["report_every"])
    while True:
        resume = (run_dir / "checkpoint.pt").is_file()
        if resume:
            ck = torch.load(run_dir / "checkpoint.pt", weights_only=False, map_location="cpu")
            done_updates = int(ck["trainer"]["updates"])
            summary_path = run_dir / "summary.json"
            if summary_path.is_file():
                summary = json.loads(summary_path.read_text())
                if summary["updates"] == done_updates and _done(cfg, summary):
                    tune.report({"updates": done_updates, "episodes": summary["episodes"],
                                 "finished": True, **recent_metrics(run_dir)})
                    return
        else:
            done_updates = 0
        cap = done_updates + piece
        if cfg.max_updates:
            cap = min(cap, cfg.max_updates)
        piece_cfg = make_config(config["preset"], {**overrides, "max_updates": cap})
        summary = train(piece_cfg, run_dir, resume=resume, quiet=True)
        finished = _done(cfg, summary) or summary["updates"] < cap
        metrics = {"updates": summary["updates"], "episodes": summary["episodes"],
                   "wall_clock_s": summary["wall_clock_s"], "finished": finished,
                   **recent_metrics(run_dir)}
        with tempfile.TemporaryDirectory() as tmp:
            for name in RUN_FILES:
                if (run_dir / name).is_file():
                    shutil.copy2(run_dir / name, Path(tmp) / name)
            tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(tmp))
        if finished:
            return


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    parser.add_argument("--seeds", type=int, default=3, help="run seeds 0..N-1")
    parser.add_argument("--seed-list", type=int, nargs="+", default=None,
                        help="these seeds instead of --seeds")
    parser.add_argument("--run-dir", type=Path, required=True,
                        help="folder of the sweep: seed_<k>/ run folders, tune/ (Tune's "
                             "results and checkpoints), the seeds' figures")
    parser.add_argument("--report-every", type=int, default=2000,
                        help="updates per piece: a report and a checkpoint after each")
    parser.add_argument("--cpus-per-trial", type=float, default=1.0)
    parser.add_argument("--max-concurrent", type=int, default=0,
                        help="trials at once (0: as many as the CPUs allow)")
    parser.add_argument("--max-failures", type=int, default=2,
                        help="retries of a crashed trial, from its last checkpoint")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to join ('auto' or HOST:PORT; default: a local Ray)")
    add_config_flags(parser, make_config("default"), show=())
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import ray
    from ray import tune

    overrides = config_overrides(args, skip=(*CLI_ARGS, "seeds", "seed_list", "report_every",
                                             "cpus_per_trial", "max_concurrent",
                                             "max_failures", "address"))
    overrides.pop("seed", None)
    make_config(args.preset, overrides)  # a bad flag fails here, before Ray starts
    seeds = args.seed_list if args.seed_list is not None else list(range(args.seeds))
    run_root = args.run_dir.resolve()
    run_root.mkdir(parents=True, exist_ok=True)
    (run_root / "sweep.json").write_text(json.dumps(
        {"preset": args.preset, "seeds": seeds, "overrides": overrides,
         "config": to_dict(make_config(args.preset, overrides)), "command": " ".join(sys.argv)},
        indent=2, default=list))
    # trials import the project from REPO (on a cluster: the same path on every node, or the
    # project installed there)
    ray.init(address=args.address, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    space = {"preset": args.preset, "overrides": overrides, "run_root": str(run_root),
             "report_every": args.report_every, "seed": tune.grid_search(seeds)}
    storage = run_root / "tune"
    resources = tune.with_resources(trial, {"cpu": args.cpus_per_trial})
    name = "sweep"
    if tune.Tuner.can_restore(str(storage / name)):
        tuner = tune.Tuner.restore(str(storage / name), trainable=resources,
                                   resume_unfinished=True, restart_errored=True)
    else:
        tuner = tune.Tuner(
            resources, param_space=space,
            tune_config=tune.TuneConfig(max_concurrent_trials=args.max_concurrent or None),
            run_config=tune.RunConfig(
                name=name, storage_path=str(storage),
                failure_config=tune.FailureConfig(max_failures=args.max_failures),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=1)))
    results = tuner.fit()
    rows = []
    for r in results:
        seed = r.config["seed"] if r.config else None
        rows.append({"seed": seed, "error": str(r.error) if r.error else None,
                     **(r.metrics or {})})
    (run_root / "seeds.json").write_text(json.dumps(rows, indent=2, default=str))
    dirs = [run_root / f"seed_{s}" for s in seeds if (run_root / f"seed_{s}" / "episodes.csv").is_file()]
    if dirs:
        from kin_train.plots import plot_seeds

        for p in plot_seeds(dirs, run_root):
            print(f"wrote {p}")
    failed = [r for r in rows if r["error"]]
    for r in rows:
        keys = ("episodes", "updates", "success", "median_error_mm", "terminated")
        print(f"seed {r['seed']}: " + ", ".join(f"{k} {r.get(k)}" for k in keys)
              + (f" (error: {r['error'][:200]})" if r["error"] else ""))
    ray.shutdown()
    return 1 if failed else 0


if __name__ == "__main__":
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")
    raise SystemExit(main())
