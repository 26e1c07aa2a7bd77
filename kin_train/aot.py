"""Ahead-of-time compiled steps for one environment (AOTInductor packages).

Eagerly, one step of a single environment (N = 1) is some 300 small tensor operations: about
0.7 ms of dispatch for microseconds of arithmetic. `torch.compile` removes the dispatch but
compiles for minutes on the first call. An AOTInductor package is the same compiled step
built once, ahead of time, into a shared library that loads in milliseconds and runs without
Python in between (about 50 µs for humanoid27's step on one AVX2 core).

    python -m kin_train.aot                     # humanoid27's packages (make install builds them)
    python -m kin_train.aot --robot unitree_g1  # another robot's
    python -m kin_train.aot --policy runs/x/policy.pt  # the actor of a policy of your own

`ReachEnv` with one environment on the CPU uses the package whose key matches it (robot,
dtype, the reward's settings, the project's source and torch's version) when its inputs need
no gradient, else its eager step; nothing else changes (tests: equal to the eager step, whole
episodes included). Likewise a loaded MLP policy (`kin_train.policy`) acting on one
observation runs its actor's package, keyed by its weights: the network, the DLS hint and the
collision repulsion's screen (the repulsion itself, needed in about 1 % of the steps, stays
eager). A single-pair rollout (`kin_train.rollout`) of such a policy takes each step as one
call of a third package, the actor's action and the env's step with it (`_PolicyStep`),
where one was built for that policy and environment. The packages live in
`$HUMANOID_MULTI_IK_AOT_DIR`, default `~/.cache/humanoid_multi_ik/aot`.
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
    n, dtype = env.num_envs, env.dtype
    example = (torch.zeros(n, env.act_dim, dtype=dtype), torch.zeros(n, env.act_dim, dtype=dtype),
               torch.zeros(n, 2, 3, dtype=dtype), torch.zeros(n, dtype=torch.long),
               torch.zeros(n, dtype=dtype))
    return _compile(_Step(env), example, path, _stem(env))


def _compile(module: torch.nn.Module, example: tuple, path: Path, stem: str) -> Path:
    """Export `module` at `example` inputs and compile it into the package `path`; other
    packages of the same `stem` (other code or settings) are removed."""
    import torch._inductor

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.pt2")
    try:
        with warnings.catch_warnings(), torch.no_grad():  # torch's own deprecations
            warnings.simplefilter("ignore", FutureWarning)
            exported = torch.export.export(module, example, strict=False)
            torch._inductor.aoti_compile_and_package(exported, package_path=str(tmp))
        os.replace(tmp, path)  # atomic: a reader sees the whole package or none
    finally:
        tmp.unlink(missing_ok=True)
    for stale in path.parent.glob(f"{stem}-*.pt2"):
        if stale != path:
            stale.unlink(missing_ok=True)
    return path


_LOADED: dict[Path, object | None] = {}  # loaders by file; None: the file failed to load


def load_step(env: ReachEnv) -> Callable | None:
    """`env`'s compiled step `(q, action, goals, t, episode_return) -> the outputs of
    `_unflatten`` if its package exists, else None."""
    if not supported(env):
        return None
    loader = _loader(step_path(env))
    if loader is None:
        return None

    def step(*inputs: torch.Tensor):
        return _unflatten(loader.run([x.contiguous() for x in inputs]))

    return step


def _loader(path: Path):
    """The package's loader (one per file and process), None if it does not exist or fails
    to load (a warning, once)."""
    if path not in _LOADED:
        if not path.exists():
            return None
        try:
            _LOADED[path] = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, 1,
                                                                  -1)
        except Exception as exc:  # a damaged file: run eagerly, and say so once
            warnings.warn(f"kin_train.aot: cannot load {path} ({type(exc).__name__}: "
                          f"{str(exc)[:120]}); running eagerly (rebuild: python -m "
                          "kin_train.aot --force)", RuntimeWarning, stacklevel=3)
            _LOADED[path] = None
    return _LOADED[path]


def weights_hash(actor: torch.nn.Module) -> str:
    """sha256 of `actor`'s state (names and values)."""
    h = hashlib.sha256()
    for name, x in actor.state_dict().items():
        h.update(name.encode())
        h.update(x.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def actor_key(actor: torch.nn.Module, weights: str | None = None) -> dict:
    """Everything the compiled step of a loaded MLP `actor` depends on: its spec and weights
    (`weights`: their `weights_hash`, computed if not given), its robot, the project's source,
    torch and the CPU."""
    return {"kind": "actor", "robot_hash": actor.robot.hash, "spec": actor.spec.to_dict(),
            "weights": weights or weights_hash(actor),
            "torch": torch.__version__, "cpu": torch.backends.cpu.get_cpu_capability(),
            "source": source_hash()}


def actor_path(actor: torch.nn.Module, weights: str | None = None) -> Path:
    """The package file of `actor`'s step: named by its robot and weights, so that packages of
    several policies live side by side and a code change replaces each one's."""
    key = actor_key(actor, weights)
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return cache_dir() / f"{_actor_stem(actor, key['weights'])}-{digest}.pt2"


def _actor_stem(actor: torch.nn.Module, weights: str) -> str:
    return f"{actor.robot.name}-actor-{weights[:12]}"


class _ActorStep(torch.nn.Module):
    """`MLPActor.step_for_export`: the action before the repulsion and the repulsion's screen."""

    def __init__(self, actor: torch.nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor):
        return self.actor.step_for_export(obs)


def actor_supported(actor: torch.nn.Module) -> bool:
    """Whether `actor` can have a package: an MLP actor of float32 weights on the CPU."""
    from kin_train.networks import MLPActor

    if not isinstance(actor, MLPActor):
        return False
    w = actor.net[0].weight
    return w.dtype == torch.float32 and w.device.type == "cpu"


def build_actor(actor: torch.nn.Module, force: bool = False) -> Path:
    """Export a loaded MLP `actor`'s step for one observation and compile it into its package
    (about 80 s for humanoid27's); an existing package is kept unless `force`."""
    weights = weights_hash(actor)
    path = actor_path(actor, weights)
    if path.exists() and not force:
        return path
    if not actor_supported(actor):
        raise ValueError("kin_train.aot: actor packages are built for MLP actors of float32 "
                         "weights on the CPU only")
    from kin_train.observation import obs_dim

    example = (torch.zeros(1, obs_dim(actor.n_joints)),)
    return _compile(_ActorStep(actor.eval()), example, path, _actor_stem(actor, weights))


def attach_actor(actor: torch.nn.Module) -> None:
    """Give a loaded MLP `actor` its compiled step (`MLPActor.aot`) if its package exists, and
    its weights' hash (`aot_weights`, for `load_policy_step`)."""
    if not actor_supported(actor):
        return
    actor.aot_weights = weights_hash(actor)
    loader = _loader(actor_path(actor, actor.aot_weights))
    if loader is not None:
        actor.aot = lambda obs: loader.run([obs.contiguous()])


# --- a policy's step and the environment's as one call ----------------------------------------

def policy_step_path(actor: torch.nn.Module, env: ReachEnv, weights: str | None = None
                     ) -> Path:
    """The package file of the policy step of `actor` in `env` (`_PolicyStep`): keyed by
    both the actor's and the step's keys."""
    key = {**step_key(env), **actor_key(actor, weights), "kind": "policy_step"}
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return cache_dir() / f"{_policy_step_stem(actor, key['weights'])}-{digest}.pt2"


def _policy_step_stem(actor: torch.nn.Module, weights: str) -> str:
    return f"{actor.robot.name}-policy-step-{weights[:12]}"


class _PolicyStep(torch.nn.Module):
    """One step of a policy rollout of one environment (`kin_train.rollout`) as one graph:
    the actor's action before its repulsion (zero for parked rows), the environment's step
    with it (`_Step`), the repulsion's clearance deficit at the configuration reached, and the
    rollout's ends. The deficit comes from the step's own SAT depths: the actor's screen
    computes the same boxes at the same configuration, so the second SAT is saved.

    Inputs: q, obs, goals, t, episode_return, held `(1,)` and arrived `(1,)` (parked rows:
    sent back by a shield, or within `within` of their goals) and `within` `()` (m; negative:
    no row arrives). Outputs: `_Step`'s, then the action, the deficit `(1,)` (zeros without a
    repulsion), arrived after the step and whether the rollout is done (every row still or
    arrived, `()`)."""

    def __init__(self, actor: torch.nn.Module, env: ReachEnv):
        super().__init__()
        from kin_train.rollout import rollout_ends  # (kin_train.rollout imports this module)

        self.actor, self.step, self.ends = actor, _Step(env), rollout_ends

    def forward(self, q: torch.Tensor, obs: torch.Tensor, goals: torch.Tensor, t: torch.Tensor,
                episode_return: torch.Tensor, held: torch.Tensor, arrived: torch.Tensor,
                within: torch.Tensor):
        action = self.actor._policy_action(obs).masked_fill((held | arrived)[:, None], 0.0)
        out = self.step(q, action, goals, t, episode_return)
        s = len(_STATE_FIELDS)
        q_next, depth, dist = out[0], out[_STATE_FIELDS.index("pair_depth") + 1], out[1 + s]
        repel = self.actor.repel
        deficit = repel._deficit(depth) if repel is not None else q.new_zeros(q.shape[0])
        return (*out, action, deficit, *self.ends(q, q_next, dist, arrived, within))


def build_policy_step(actor: torch.nn.Module, env: ReachEnv, force: bool = False) -> Path:
    """Export the policy step of a loaded MLP `actor` in the one-environment `env` and compile
    it into its package (about a minute and a half for humanoid27's)."""
    weights = weights_hash(actor)
    path = policy_step_path(actor, env, weights)
    if path.exists() and not force:
        return path
    if not (actor_supported(actor) and supported(env) and env.num_envs == 1
            and env.dtype == torch.float32):
        raise ValueError("kin_train.aot: policy steps are built for MLP actors of float32 "
                         "weights and one float32 environment of the quasi-static ZMP, on "
                         "the CPU")
    n = env.act_dim
    from kin_train.observation import obs_dim

    # (two distinct flag tensors: one tensor passed twice would be exported as one input)
    example = (torch.zeros(1, n), torch.zeros(1, obs_dim(n)), torch.zeros(1, 2, 3),
               torch.zeros(1, dtype=torch.long), torch.zeros(1), torch.zeros(1, dtype=torch.bool),
               torch.zeros(1, dtype=torch.bool), torch.tensor(-1.0))
    return _compile(_PolicyStep(actor.eval(), env), example, path,
                    _policy_step_stem(actor, weights))


def load_policy_step(actor: torch.nn.Module, env: ReachEnv) -> Callable | None:
    """The compiled policy step of `actor` (a loaded policy's, with `aot_weights`) in `env`
    if its package exists, as `step(obs, held, arrived, within) -> (obs, reward, info,
    arrived, done)`, which advances `env` (`ReachEnv.advance`), or None where the actor's
    repulsion must act (a deficit at the configuration reached); then `env` is unchanged and
    the caller takes the step with the actor's full output."""
    weights = getattr(actor, "aot_weights", None)
    fits = (weights is not None
            and getattr(actor, "aot", None) is not None  # the one switch for a policy's packages
            and supported(env) and env.num_envs == 1 and env.dtype == torch.float32
            and actor.matmul_dtype is None
            and actor.normalizer.mean.dtype == torch.float32)  # the weights as they were loaded
    if not fits:
        return None
    loader = _loader(policy_step_path(actor, env, weights))
    if loader is None:
        return None
    repel = actor.repel is not None

    def step(obs: torch.Tensor, held: torch.Tensor, arrived: torch.Tensor,
             within: torch.Tensor):
        flat = loader.run([env.q.contiguous(), obs.contiguous(), env.goals.contiguous(),
                           env.t, env.episode_return, held, arrived, within])
        *out, _, deficit, arrived, done = flat
        if repel and actor.repel_enabled and bool(deficit > 0):
            return None
        obs, reward, _, _, info = env.advance(_unflatten(out))
        return obs, reward, info, arrived, done

    return step


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Build the AOTInductor packages of one "
                                     "environment's step (N = 1) and of a policy's actor for "
                                     "one observation, for each robot given.")
    parser.add_argument("--robot", nargs="+", default=["humanoid27"],
                        help="robot names or config paths (default: humanoid27)")
    parser.add_argument("--dtype", choices=["float32", "float64"], default="float32",
                        help="the environment step's dtype (actors: float32)")
    parser.add_argument("--policy", type=Path, default=None,
                        help="the policy file whose actor to build (default: each robot's "
                             "shipped policy, if it has one)")
    parser.add_argument("--force", action="store_true", help="rebuild existing packages")
    args = parser.parse_args(argv)
    from kin_train.env import EnvConfig, ReachEnv
    from kin_train.model import KinematicModel
    from kin_train.policy import load_policy, shipped_policy
    from robot import load_robot

    torch.set_num_threads(1)
    for name in args.robot:
        robot = load_robot(name)
        model = KinematicModel(robot, dtype=getattr(torch, args.dtype))
        env = ReachEnv(EnvConfig(num_envs=1, pool_size=1), model=model)
        _build(f"{robot.name}: one environment's step", step_path(env),
               functools.partial(build_step, env, force=args.force), args.force)
        policy_file = args.policy or shipped_policy(robot.name)
        if policy_file.is_file():
            actor = load_policy(policy_file, robot).actor
            if actor_supported(actor):
                _build(f"{robot.name}: the actor of {policy_file}", actor_path(actor),
                       functools.partial(build_actor, actor, force=args.force), args.force)
                if args.dtype == "float32":
                    _build(f"{robot.name}: the policy step of {policy_file}",
                           policy_step_path(actor, env),
                           functools.partial(build_policy_step, actor, env, force=args.force),
                           args.force)
    return 0


def _build(what: str, path: Path, build: Callable[[], Path], force: bool) -> None:
    if path.exists() and not force:
        print(f"{what}: {path} is up to date")
        return
    print(f"{what}: compiling (a minute or two) ...", flush=True)
    start = time.perf_counter()
    build()
    print(f"{what}: wrote {path} in {time.perf_counter() - start:.0f} s", flush=True)


if __name__ == "__main__":
    sys.exit(main())
