"""Training CLI: `python -m kin_train.train --preset default` (what `make train` runs).

Every config field is a flag (`--help` lists them all), e.g.

    python -m kin_train.train --preset paper --run-dir runs/paper
    python -m kin_train.train --preset default --env.num_envs 512 --apg.lr 3e-4
    python -m kin_train.train --resume runs/paper          # continue a killed run

A run directory holds `config.json`, `checkpoint.pt` (everything needed to resume, replay buffer
included, written atomically every `checkpoint_every` updates and at the end), `policy.pt`
(the policy alone, docs/design.md contract: with `validate_every` the best on held-out validation
pairs, `validation.csv`, and the last one as `policy_last.pt`), `episodes.csv`, `updates.csv`
and the paper's Fig. 4 and Fig. 5 as `fig4_reward.png`, `fig5_error.png`.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time
import types
import typing
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import torch

from kin_train.config import PRESETS, TrainConfig, from_dict, make_config, to_dict
from kin_train.outputs import output_error, prepare_output, strict_json
from kin_train.policy import (
    CheckpointError,
    atomic_torch_save,
    atomic_write_json,
    safe_torch_load,
    state_mismatch,
)
from robot import DEFAULT_ROBOT, RobotDescriptionError, load_robot

EPISODE_FIELDS = ["episode", "env_steps", "updates", "wall_s", "avg_reward", "return", "length",
                  "err_left_mm", "err_right_mm", "terminated", "collided", "success"]


def make_trainer(cfg: TrainConfig):
    if cfg.algo == "apg":
        from kin_train.apg import APGTrainer

        return APGTrainer(cfg)
    if cfg.algo == "ddpg":
        from kin_train.ddpg import DDPGTrainer

        return DDPGTrainer(cfg)
    raise ValueError(f"unknown algo {cfg.algo!r} (expected 'apg' or 'ddpg')")


# --- CLI ------------------------------------------------------------------------------------
def _field_docs(cls) -> dict[str, str]:
    """Field docstrings (the string literal after each field in the class body)."""
    import ast
    import inspect
    import textwrap

    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    docs, body = {}, tree.body[0].body
    for a, b in zip(body, body[1:], strict=False):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = " ".join(str(b.value.value).split())
    return docs


#: The flags `--help` shows; `--help-all` shows every field.
COMMON_FLAGS = ("robot", "seed", "time_budget_s", "max_updates", "validate_every", "threads",
                "device", "env.num_envs", "apg.horizon", "apg.lr")


def add_config_flags(parser: argparse.ArgumentParser, obj: Any, prefix: str = "",
                     show: tuple[str, ...] | None = None) -> None:
    """One `--PREFIXFIELD` flag per field of the config dataclass `obj` (nested ones with a
    dotted prefix), typed like the field, default None (not given), the field's docstring and
    its value in `obj` as help; only the flags in `show` are listed (None: all).
    `config_overrides` turns the parsed flags back into make_config's nested dict."""
    docs = _field_docs(type(obj))
    hints = typing.get_type_hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        name = f"{prefix}{f.name}"
        if is_dataclass(value):
            add_config_flags(parser, value, f"{name}.", show)
            continue
        # argparse %-formats help strings: a literal percent sign must be doubled
        help_text = f"{docs.get(f.name, '')} (default preset: {value!r})".replace("%", "%%")
        if show is not None and name not in show:
            help_text = argparse.SUPPRESS
        if isinstance(value, bool):
            parser.add_argument(f"--{name}", type=lambda s: s.lower() in ("1", "true", "yes"),
                                default=None, metavar="BOOL", help=help_text)
        elif isinstance(value, tuple):
            parser.add_argument(f"--{name}", type=int, nargs="+", default=None, help=help_text)
        elif value is None:  # an optional field (`T | None`): typed by its annotation's T
            hint = hints[f.name]
            inner = [t for t in typing.get_args(hint) if t is not types.NoneType]
            if not isinstance(hint, types.UnionType) or len(inner) != 1:
                raise TypeError(f"add_config_flags: {name} defaults to None but is {hint}")
            parser.add_argument(f"--{name}", type=inner[0], default=None, help=help_text)
        else:
            parser.add_argument(f"--{name}", type=type(value), default=None, help=help_text)


def config_overrides(args: argparse.Namespace, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The config flags given (see `add_config_flags`) as a nested dict, leaving out the
    parser's other arguments `skip`."""
    out: dict[str, Any] = {}
    for key, value in vars(args).items():
        if value is None or key in skip:
            continue
        parts = key.split(".")
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = tuple(value) if isinstance(value, list) else value
    return out


CLI_ARGS = ("preset", "run_dir", "resume", "quiet", "help_all")  # build_parser's arguments that are no field


def build_parser(full_help: bool = False) -> argparse.ArgumentParser:
    """The CLI; its `--help` lists the common settings, `--help-all` (full_help) every one."""
    parser = argparse.ArgumentParser(
        prog="python -m kin_train.train",
        description="Train a multi-goal IK policy on the batched kinematic model. "
                    + ("Every setting:" if full_help else
                       "The common settings (--help-all lists all of them, each with the "
                       "default preset's value; other presets: kin_train/config.py)."))
    parser.add_argument("--help-all", action="store_true",
                        help="list every setting of the training configuration")
    parser.add_argument("--preset", default=None, choices=sorted(PRESETS),
                        help="configuration preset (default: default); flags below override "
                             "its fields; not with --resume, whose run folder holds its own")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="output folder (default runs/<preset>-<timestamp>)")
    parser.add_argument("--resume", type=Path, default=None,
                        help="continue the run in this folder from its checkpoint")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_config_flags(parser, make_config("default"), show=None if full_help else COMMON_FLAGS)
    return parser


# --- logging --------------------------------------------------------------------------------
class CsvLog:
    """Append-only CSV that survives crashes (flushed per write); on resume it is cut back to
    the rows the checkpoint knows about, re-laid out by column name under `header` (a log
    written by older code may lack a column: `fill` gives its value, e.g. weights = live)."""

    def __init__(self, path: Path, header: list[str], keep_rows: int | None = None,
                 fill: dict[str, str] | None = None):
        self.path, self.header = path, header
        if keep_rows is not None and path.exists():
            with open(path, newline="") as f:
                rows = list(csv.DictReader(f))[:keep_rows]
            with open(path, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
                w.writeheader()
                w.writerows([{**(fill or {}), **{k: v for k, v in r.items() if v is not None}}
                             for r in rows])
        elif not path.exists() or keep_rows is None:
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(header)
        self.file = open(path, "a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=header, extrasaction="ignore")

    def write(self, rows: list[dict]) -> None:
        if rows:
            try:
                self.writer.writerows(rows)
                self.file.flush()
            except OSError as exc:
                raise output_error(self.path, exc) from exc

    def close(self) -> None:
        self.file.close()


def machine_description() -> str:
    """CPU architecture, core count, torch's CPU capability (AVX2, AVX512, ...: the update rate
    differed some 2x between two such machines) and torch version."""
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, " \
           f"{torch.backends.cpu.get_cpu_capability()}, torch {torch.__version__}, " \
           f"{platform.system()}"


# --- the loop -------------------------------------------------------------------------------
def check_schedule(cfg: TrainConfig) -> None:
    """The APG learning rate follows counted progress (`updates / max_updates`, else
    `episodes / max_episodes`), so that the same seed gives the same run and a resumed run
    continues as the uninterrupted one would; a time budget only stops a run. A decaying
    schedule therefore needs a counted horizon: ValueError without one."""
    a = cfg.apg
    if cfg.algo == "apg" and a.lr != a.lr_final and not (cfg.max_updates or cfg.max_episodes):
        raise ValueError("the APG learning rate decays from apg.lr to apg.lr_final over counted "
                         "updates, so it needs a horizon: give --max_updates N (a time budget "
                         "only stops the run), or --apg.lr_final equal to --apg.lr for a "
                         "constant rate")


CHECKPOINT_KEYS = ("trainer", "elapsed_s")


def train(cfg: TrainConfig, run_dir: Path, resume: bool = False, quiet: bool = False) -> dict:
    """Run (or resume) training into `run_dir`; returns a summary dict. The run folder is
    checked (created, writable, stale temporaries of killed writes removed) before anything
    else; a checkpoint is read before the trainer is built."""
    check_schedule(cfg)
    prepare_output(run_dir, "--run-dir")
    torch.set_num_threads(cfg.threads)
    ckpt_path = run_dir / "checkpoint.pt"
    if resume:
        sd = safe_torch_load(ckpt_path, "checkpoint")
        missing = [k for k in CHECKPOINT_KEYS if k not in sd]
        if missing:
            raise CheckpointError(f"checkpoint {ckpt_path} is not a training checkpoint (it "
                                  f"has no {missing[0]!r})")
    trainer = make_trainer(cfg)
    elapsed0 = budget0 = 0.0
    n_update_rows = None
    if resume:
        try:
            trainer.load_state_dict(sd["trainer"])
        except Exception as exc:
            why = state_mismatch(trainer.state_dict(), sd["trainer"], "trainer.") or \
                f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0][:160]}"
            raise CheckpointError(f"checkpoint {ckpt_path} does not fit this run's "
                                  f"configuration ({why}); was it made with other settings?"
                                  ) from exc
        elapsed0 = sd["elapsed_s"]
        budget0 = sd.get("budget_s", elapsed0)  # checkpoints from before the warm-up option
        n_update_rows = sd.get("update_rows", 0)
    else:
        atomic_write_json(run_dir / "config.json", to_dict(cfg))
    episodes = CsvLog(run_dir / "episodes.csv", EPISODE_FIELDS,
                      keep_rows=trainer.tracker.episodes if resume else None)
    update_fields = ["updates", "env_steps", "wall_s"]
    updates_log: CsvLog | None = None
    update_rows = n_update_rows or 0

    from tqdm import tqdm

    validator, best, validation_rows = None, None, 0
    if cfg.validate_every:
        from kin_train.validation import ValidationWorker

        validator = ValidationWorker(trainer.model.robot, cfg.validate_pairs, cfg.validate_seed,
                                     cfg.device)
        if resume:
            best, validation_rows = sd.get("best_validation"), sd.get("validation_rows", 0)
        validation_log = CsvLog(run_dir / "validation.csv",
                                ["updates", "weights", "success_1cm", "success_2cm",
                                 "median_error_mm", "any_violation", "wall_s"],
                                keep_rows=validation_rows if resume else None,
                                fill={"weights": "live"})  # logs from before the average
    best_path = run_dir / "policy_best.pt"

    # the update last validated: a resumed run that is already finished must not log it twice
    validated_at = sd.get("validated_at", -1) if resume and validator is not None else -1
    submitted_s: dict[int, float] = {}  # when each update's weights went to the worker

    def validate() -> None:
        """Hand the current weights (the live actor, its average if kept) to the worker; wait
        only if it is more than one validation behind."""
        nonlocal validated_at
        if trainer.updates == validated_at:
            return
        validated_at = trainer.updates
        actors = trainer.actors()
        collect(keep=len(actors))
        submitted_s[trainer.updates] = round(elapsed(), 2)
        for weights in actors:
            validator.submit(trainer.updates, weights, trainer.policy(weights))

    def collect(keep: int | None = None) -> None:
        """Log the finished validations in order and keep the best policy (`keep`: wait until
        at most that many are pending)."""
        nonlocal best, validation_rows
        for (updates, weights, payload), res in validator.collect(keep):
            result = {"weights": weights, **res.row(), "wall_s": submitted_s[updates]}
            validation_log.write([result])
            validation_rows += 1
            if best is None or result["success_1cm"] > best["success_1cm"]:
                best = result
                atomic_torch_save(payload, best_path)

    bar = tqdm(total=cfg.time_budget_s or None, disable=quiet, unit="s", dynamic_ncols=True,
               bar_format="{l_bar}{bar}| {n:.0f}/{total_fmt}s {postfix}", file=sys.stderr)
    start = time.time()
    last_ckpt = trainer.updates
    recent: list[dict] = []

    # the budget's clock; with budget_after_warmup it starts once this process's first update
    # (and its compile) is done, so a resumed run does not count its recompile either
    budget_start = None if cfg.budget_after_warmup else start
    warmup_s = 0.0

    def elapsed() -> float:
        return elapsed0 + time.time() - start

    def budget_used() -> float:
        return budget0 + (time.time() - budget_start if budget_start is not None else 0.0)

    def progress() -> float:
        """Share of the run done, counted: updates / max_updates or episodes / max_episodes
        (the larger), never the clock, so that a run is the same on any machine and load
        and a resumed run continues as the uninterrupted one (check_schedule)."""
        shares = [trainer.updates / cfg.max_updates if cfg.max_updates else 0.0,
                  trainer.tracker.episodes / cfg.max_episodes if cfg.max_episodes else 0.0]
        return max(shares)

    def save() -> None:
        if validator is not None:  # the checkpoint holds every validation submitted so far
            collect(keep=0)
        atomic_torch_save({"trainer": trainer.state_dict(), "config": to_dict(cfg),
                           "elapsed_s": elapsed(), "budget_s": budget_used(),
                           "update_rows": update_rows,
                           "policy": trainer.policy(), "best_validation": best,
                           "validation_rows": validation_rows, "validated_at": validated_at},
                          ckpt_path)

    def finished() -> bool:
        return bool((cfg.time_budget_s and budget_used() >= cfg.time_budget_s)
                    or (cfg.max_wall_s and elapsed() >= cfg.max_wall_s)
                    or (cfg.max_episodes and trainer.tracker.episodes >= cfg.max_episodes)
                    or (cfg.max_updates and trainer.updates >= cfg.max_updates))

    steps_at, time_at = trainer.env_steps, time.time()
    while not finished():
        trainer.progress = progress()
        records, stats = trainer.iterate()
        now = elapsed()
        if budget_start is None and stats:
            budget_start, warmup_s = time.time(), now - elapsed0
        for r in records:
            r.update(env_steps=trainer.env_steps, updates=trainer.updates, wall_s=round(now, 2))
        episodes.write(records)
        recent = (recent + records)[-1000:]
        if stats:
            if updates_log is None:
                update_fields += sorted(stats)
                updates_log = CsvLog(run_dir / "updates.csv", update_fields,
                                     keep_rows=update_rows if resume else None)
            if trainer.updates % 10 == 0:
                updates_log.write([{"updates": trainer.updates, "env_steps": trainer.env_steps,
                                    "wall_s": round(now, 2), **stats}])
                update_rows += 1
        if validator is not None:
            if trainer.updates % cfg.validate_every == 0:
                validate()
            collect()
        if trainer.updates - last_ckpt >= cfg.checkpoint_every:
            save()
            last_ckpt = trainer.updates
        if time.time() - time_at > 2.0 and not quiet:
            rate = (trainer.env_steps - steps_at) / (time.time() - time_at)
            steps_at, time_at = trainer.env_steps, time.time()
            succ = sum(r["success"] for r in recent) / max(len(recent), 1)
            err = sorted(max(r["err_left_mm"], r["err_right_mm"]) for r in recent)
            med = err[len(err) // 2] if err else float("nan")
            used = budget_used()
            bar.n = min(used, cfg.time_budget_s) if cfg.time_budget_s else used
            bar.set_postfix_str(f"ep {trainer.tracker.episodes} upd {trainer.updates} "
                                f"{rate:,.0f} steps/s success {succ:.1%} median err {med:.1f} mm")
    bar.close()
    if validator is not None:
        validate()
    save()
    if validator is not None:
        validator.close()
    last = trainer.policy()
    atomic_torch_save(last, run_dir / "policy_last.pt")
    if validator is not None and best_path.exists():
        os.replace(best_path, run_dir / "policy.pt")
    else:
        atomic_torch_save(last, run_dir / "policy.pt")
    episodes.close()
    if updates_log:
        updates_log.close()
    if validator is not None:
        validation_log.close()
    summary = {"run_dir": str(run_dir), "robot": trainer.model.robot.name,
               "episodes": trainer.tracker.episodes,
               "updates": trainer.updates, "env_steps": trainer.env_steps,
               "wall_clock_s": round(elapsed(), 1), "budget_s": round(budget_used(), 1),
               "warmup_s": round(warmup_s, 1), "machine": machine_description(),
               "policy": "best on validation" if best else "last",
               "best_validation": best,
               "command": " ".join(sys.argv)}
    atomic_write_json(run_dir / "summary.json", summary)
    try:
        from kin_train.plots import plot_run

        plot_run(run_dir)
    except Exception as exc:  # a plotting problem must not lose a finished run
        print(f"warning: plotting failed: {exc}", file=sys.stderr)
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.help_all:
        build_parser(full_help=True).print_help()
        return 0
    run_dir = args.resume or args.run_dir
    try:
        if args.resume and args.preset is not None:
            raise ValueError(f"--preset does not go with --resume: {args.resume}/config.json "
                             "holds the run's configuration (flags given with --resume "
                             "override single fields of it)")
        if args.resume:
            cfg_path = args.resume / "config.json"
            if not cfg_path.is_file():
                raise CheckpointError(f"{cfg_path} not found: is {args.resume} a run folder?")
            cfg = from_dict(json.loads(cfg_path.read_text()))
            # flags given with --resume override the stored configuration (e.g. a budget)
            from kin_train.config import _apply

            _apply(cfg, config_overrides(args, CLI_ARGS))
            run_dir, resume = args.resume, True
        else:
            preset = args.preset or "default"
            cfg = make_config(preset, config_overrides(args, CLI_ARGS))
            stamp = time.strftime("%Y%m%d-%H%M%S")
            name = preset if cfg.robot == DEFAULT_ROBOT else f"{preset}-{Path(cfg.robot).stem}"
            run_dir, resume = args.run_dir or Path("runs") / f"{name}-{stamp}", False
            if (run_dir / "checkpoint.pt").exists():
                raise CheckpointError(f"{run_dir} already holds a run: use --resume {run_dir} "
                                      "or another --run-dir")
        for warning in load_robot(cfg.robot).limit_warnings:
            print(f"warning: {warning}", file=sys.stderr)
        summary = train(cfg, run_dir, resume=resume, quiet=args.quiet)
    except (CheckpointError, ValueError, RobotDescriptionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a file-size limit, a folder it cannot write
        kept = ""
        if run_dir is not None and (Path(run_dir) / "checkpoint.pt").is_file():
            kept = (f"; the last good checkpoint {Path(run_dir) / 'checkpoint.pt'} is intact: "
                    f"continue with --resume {run_dir}")
        print(f"error: {exc}{kept}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        kept = ""
        if run_dir is not None and (Path(run_dir) / "checkpoint.pt").is_file():
            kept = (f"; {Path(run_dir) / 'checkpoint.pt'} holds the last checkpoint: continue "
                    f"with --resume {run_dir}")
        print(f"interrupted{kept}", file=sys.stderr)
        return 130
    print(strict_json(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
