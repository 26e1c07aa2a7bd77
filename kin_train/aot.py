"""Ahead-of-time compiled steps for one environment (AOTInductor packages).

Eagerly, one step of a single environment (N = 1) is some 300 small tensor operations: about
0.7 ms of dispatch for microseconds of arithmetic. `torch.compile` removes the dispatch but
compiles for minutes on the first call. An AOTInductor package is the same compiled step
built once, ahead of time, into a shared library that loads in milliseconds and runs without
Python in between (about 50 µs for humanoid27's step on one AVX2 core).

    python -m kin_train.aot                     # build humanoid27's package (make install does)
    python -m kin_train.aot --robot unitree_g1  # another robot's

`ReachEnv` with one environment on the CPU uses the package whose key matches it (robot,
dtype, the reward's settings, the project's source and torch's version) when its inputs need
no gradient, else its eager step; nothing else changes (tests: equal to the eager step, whole
episodes included). The packages live in `$HUMANOID_MULTI_IK_AOT_DIR`, default
`~/.cache/humanoid_multi_ik/aot`.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from kin_train.env import ReachEnv

#: The EnvConfig fields a step's pure part depends on (the rest steer resets and pools).
STEP_FIELDS = ("alpha", "lam", "beta", "tolerance", "min_margin", "zmp", "episode_length",
               "terminate_on_violation")
_PACKAGES = ("kin_train", "robot")


def cache_dir() -> Path:
    """Where packages are built and looked up."""
    root = os.environ.get("HUMANOID_MULTI_IK_AOT_DIR")
    return Path(root) if root else Path.home() / ".cache" / "humanoid_multi_ik" / "aot"


@functools.lru_cache(maxsize=1)
def source_hash() -> str:
    """sha256 of the project's Python sources (kin_train, robot): any change of the code makes
    every package stale."""
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent
    for package in _PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def step_key(env: ReachEnv) -> dict:
    """Everything the compiled step of `env` depends on."""
    return {"kind": "step", "robot_hash": env.model.robot.hash,
            "dtype": str(env.dtype).removeprefix("torch."), "num_envs": env.num_envs,
            "kappa": env.kappa, **{k: getattr(env.cfg, k) for k in STEP_FIELDS},
            "torch": torch.__version__, "cpu": torch.backends.cpu.get_cpu_capability(),
            "source": source_hash()}


def step_path(env: ReachEnv) -> Path:
    """The package file of `env`'s step."""
    key = json.dumps(step_key(env), sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:20]
    return cache_dir() / f"{_stem(env)}-{digest}.pt2"


def _stem(env: ReachEnv) -> str:
    return f"{env.model.robot.name}-{str(env.dtype).removeprefix('torch.')}-step"


class _Step(torch.nn.Module):
    """The pure part of `ReachEnv.step` without the momentum ZMP (`_transition_tensors`, the
    counters, the reached hands and the episode's ends), its outputs as a flat tuple (see
    `_unflatten`)."""

    def __init__(self, env: ReachEnv):
        super().__init__()
        self.env = env

    def forward(self, q: torch.Tensor, action: torch.Tensor, goals: torch.Tensor,
                t: torch.Tensor, episode_return: torch.Tensor):
        env = self.env
        q, state, dist, collided, unstable, terms, reward, obs, margin, _ = \
            env._transition_tensors(q, action, goals)
        return (q, *(getattr(state, f) for f in _STATE_FIELDS), dist, collided, unstable,
                *(terms[k] for k in _TERMS), reward, obs, margin, t + 1, episode_return + reward,
                dist < env.cfg.tolerance, *env._ends(t + 1, collided, unstable))


_STATE_FIELDS = ("hands", "spine_top", "com", "zmp", "margin", "pair_depth")
_TERMS = ("reach", "violation", "hand_bonus", "success")


def _unflatten(flat: list[torch.Tensor]):
    """The flat outputs of `_Step`: the outputs of `_transition_tensors` but the momentum
    state, then the counters t and return after the step, the reached hands, terminated and
    truncated."""
    from kin_train.model import KinematicState

    s = len(_STATE_FIELDS)
    q, state = flat[0], KinematicState(*flat[1:1 + s])
    dist, collided, unstable = flat[1 + s:4 + s]
    terms = dict(zip(_TERMS, flat[4 + s:8 + s]))
    reward, obs, margin = flat[8 + s:11 + s]
    return (q, state, dist, collided, unstable, terms, reward, obs, margin, *flat[11 + s:])


def supported(env: ReachEnv) -> bool:
    """Whether `env`'s step can have a package: the quasi-static ZMP, on the CPU."""
    return env.momentum is None and env.device.type == "cpu"


def build_step(env: ReachEnv, force: bool = False) -> Path:
    """Export `env`'s step and compile it into its package (about a minute for humanoid27);
    an existing package is kept unless `force`."""
    path = step_path(env)
    if path.exists() and not force:
        return path
    if not supported(env):
        raise ValueError("kin_train.aot: packages are built for the quasi-static ZMP on the "
                         "CPU only")
    import torch._inductor

    n, dtype = env.num_envs, env.dtype
    example = (torch.zeros(n, env.act_dim, dtype=dtype), torch.zeros(n, env.act_dim, dtype=dtype),
               torch.zeros(n, 2, 3, dtype=dtype), torch.zeros(n, dtype=torch.long),
               torch.zeros(n, dtype=dtype))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.pt2")
    try:
        with warnings.catch_warnings():  # torch's own deprecations, not ours to fix
            warnings.simplefilter("ignore", FutureWarning)
            exported = torch.export.export(_Step(env), example, strict=False)
            torch._inductor.aoti_compile_and_package(exported, package_path=str(tmp))
        os.replace(tmp, path)  # atomic: a reader sees the whole package or none
    finally:
        tmp.unlink(missing_ok=True)
    for stale in path.parent.glob(f"{_stem(env)}-*.pt2"):  # other code or settings
        if stale != path:
            stale.unlink(missing_ok=True)
    return path


_LOADED: dict[Path, object | None] = {}  # loaders by file; None: the file failed to load


def load_step(env: ReachEnv) -> Callable | None:
    """`env`'s compiled step `(q, action, goals, t, episode_return) -> the outputs of
    `_unflatten`` if its package exists, else None."""
    if not supported(env):
        return None
    path = step_path(env)
    if path not in _LOADED:
        if not path.exists():
            return None
        try:
            _LOADED[path] = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, 1,
                                                                  -1)
        except Exception as exc:  # a damaged file: step eagerly, and say so once
            warnings.warn(f"kin_train.aot: cannot load {path} ({type(exc).__name__}: "
                          f"{str(exc)[:120]}); stepping eagerly (rebuild: python -m "
                          "kin_train.aot --force)", RuntimeWarning, stacklevel=2)
            _LOADED[path] = None
    loader = _LOADED[path]
    if loader is None:
        return None

    def step(*inputs: torch.Tensor):
        return _unflatten(loader.run([x.contiguous() for x in inputs]))

    return step


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build the AOTInductor package of one "
                                     "environment's step (N = 1) for each robot given.")
    parser.add_argument("--robot", nargs="+", default=["humanoid27"],
                        help="robot names or config paths (default: humanoid27)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    parser.add_argument("--force", action="store_true", help="rebuild an existing package")
    args = parser.parse_args(argv)
    from kin_train.env import EnvConfig, ReachEnv
    from kin_train.model import KinematicModel
    from robot import load_robot

    torch.set_num_threads(1)
    for name in args.robot:
        model = KinematicModel(load_robot(name), dtype=getattr(torch, args.dtype))
        env = ReachEnv(EnvConfig(num_envs=1, pool_size=1), model=model)
        path = step_path(env)
        if path.exists() and not args.force:
            print(f"{model.robot.name}: {path} is up to date")
            continue
        print(f"{model.robot.name}: compiling one environment's step (about a minute) ...",
              flush=True)
        start = time.perf_counter()
        build_step(env, force=args.force)
        print(f"{model.robot.name}: wrote {path} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
