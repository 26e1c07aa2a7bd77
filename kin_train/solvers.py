"""Named IK solvers behind one interface: built once, then `solve(q_start, goals)` for a batch
or a single pair, as often as needed.

    from kin_train.solvers import make_solver
    solver = make_solver("hybrid", robot)          # loads the policy, keeps the fallback's pool
    result = solver.solve(q_start, goals)          # (N, n), (N, 2, 3) -> SolveResult
    result.q_final, result.iterations, result.solve_time_s, result.info

A solver keeps its warm state between calls (the loaded policy, its models, compiled graphs per
batch size, the fallback's pool of postures, mink's MuJoCo model); what the first call of a
batch size costs on top (compilation, the pool's sampling) is reported in `info` apart from
`solve_time_s`. Every solver starts from `q_start` and returns its whole path (control steps or
iterations), which `kin_train.evaluate` judges the same way for all of them.

Add your own with `@register`: a subclass of `Solver` with a `name`, a `description` and a
`solve`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch

from kin_train.ik.common import SolveResult
from kin_train.model import KinematicModel
from kin_train.policy import CheckpointError, Policy, default_policy_path, load_policy
from robot import RobotModel, load_robot

#: Policy steps before refinement in `policy+refine` and `hybrid`: by then the policy has done
#: most of what it can (docs/evaluation.md), and the fallback solves the rest for less.
REFINE_AFTER_STEPS = 60
#: A policy rollout stops a pair once both its hands are within this (m) of their goals, and
#: ends once every pair is so or still: an IK answer to a tenth of the success tolerance, and
#: what the policy would add after it, `policy+refine` and `hybrid` hand to the refinement,
#: which does it in an iteration or two (an N = 1 query takes 26 steps instead of 45 at the
#: median of 100 pairs).
HANDOVER_M = 1e-3
#: Refinement iterations in `hybrid` (policy+refine: kin_train.deploy.refine's 12): rows a short
#: refinement leaves go to the fallback, which solves them for less.
HYBRID_REFINE_ITERS = 4
NEAR_GOAL_SIGMA = 0.03  # rad
MATMUL_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}

SOLVERS: dict[str, type[Solver]] = {}


def register(cls: type[Solver]) -> type[Solver]:
    """Class decorator: make a solver available by its `name`."""
    SOLVERS[cls.name] = cls
    return cls


def make_solver(name: str, robot: RobotModel | str | Path | KinematicModel, **settings
                ) -> Solver:
    """The solver `name` (a key of SOLVERS) for `robot` (or a float64 KinematicModel of it,
    shared with the judge), with its settings (see each class)."""
    if name not in SOLVERS:
        raise ValueError(f"unknown solver {name!r}; choose from {', '.join(SOLVERS)}")
    model64 = robot if isinstance(robot, KinematicModel) else \
        KinematicModel(load_robot(robot), dtype=torch.float64)
    return SOLVERS[name](model64, **settings)


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AVX-512 BF16 or AMX tiles).
    Without them oneDNN emulates bfloat16, some 45x slower than float32."""
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)


def resolve_matmul(name: str) -> str:
    """The actor's matmul dtype for `name` ("float32", "bfloat16", or "auto": bfloat16 where
    the CPU has native bfloat16 matmuls, float32 elsewhere)."""
    if name == "auto":
        return "bfloat16" if native_bfloat16() else "float32"
    if name not in MATMUL_DTYPES:
        from kin_train.rollout import InputError

        raise InputError(f"unknown matmul dtype {name!r}; choose from auto, float32, bfloat16")
    return name


class Solver:
    """A solver of one robot's goal pairs (see the module docstring)."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""

    def __init__(self, model64: KinematicModel):
        self.model64 = model64
        self.robot = model64.robot

    def solve(self, q_start, goals) -> SolveResult:
        """Solve N pairs from `q_start (N, n)` (rad) to `goals (N, 2, 3)` (m, world frame)."""
        raise NotImplementedError

    def _inputs(self, q_start, goals) -> tuple[torch.Tensor, torch.Tensor]:
        from kin_train.rollout import validate_inputs

        return validate_inputs(q_start, goals, f"solver {self.name}", self.robot)


@register
class PolicySolver(Solver):
    """The learned policy rolled out on the kinematic model (all pairs at once)."""

    name = "policy"
    description = ("learned policy, batched kinematic rollout (150 control steps, fewer once "
                   "every pair is still or has both hands within 1 mm of its goals, where "
                   "it stops), as trained")
    shield = False
    repel = True
    handover = HANDOVER_M
    #: batches up to this size roll out one pair after the other where one pair runs compiled
    #: (kin_train.aot): humanoid27's policy 5.0 against 17.1 ms a pair at 64 pairs, eager
    #: batches (bench_latency's pairs, one AVX-512 core); larger eager batches amortise better
    one_at_a_time = 64

    def __init__(self, model64: KinematicModel, checkpoint: Path | str | None = None,
                 steps: int | None = None, compile: bool = False, matmul: str = "auto"):
        super().__init__(model64)
        from kin_train.networks import MLPActor, compiled_actor

        self.path = Path(checkpoint) if checkpoint is not None else \
            default_policy_path(self.robot)
        self.policy: Policy = load_policy(self.path, self.robot)
        self.matmul = resolve_matmul(matmul)
        if not isinstance(self.policy.actor, MLPActor):
            self.matmul = "float32"
        # "auto" picks per call: bfloat16 (where native) pays only for batches, and one pair
        # runs the actor's compiled float32 step (kin_train.aot), which takes no autocast
        self.matmul_auto = matmul == "auto" and self.matmul != "float32"
        self._mlp = self.policy.actor if isinstance(self.policy.actor, MLPActor) else None
        self.repulsion = getattr(self.policy.actor, "repel", None) is not None
        if self.repulsion and not self.repel:
            # the refining solvers run the shielded policy, whose every step is valid anyway:
            # the repulsion would double their rollout's time for nothing
            self.policy.actor.repel_enabled = self.repulsion = False
        self.steps, self.compile = steps, compile
        self.model32 = KinematicModel(self.robot, dtype=torch.float32, compile=compile)
        if compile:
            self.policy.actor = compiled_actor(self.policy.actor)
        self._warm: set[int] = set()  # batch sizes already compiled
        # whether one pair runs through the compiled policy step (kin_train.aot)
        self.one_pair_compiled = self._one_pair_compiled()

    def _one_pair_compiled(self) -> bool:
        from kin_train import aot
        from kin_train.env import EnvConfig, ReachEnv

        if self.compile or self._mlp is None or not (self.matmul_auto or
                                                     self.matmul == "float32"):
            return False
        env = ReachEnv(EnvConfig(num_envs=1, auto_reset=False, pool_size=0), model=self.model32)
        return aot.load_policy_step(self._mlp, env) is not None

    def rollout(self, q0: torch.Tensor, g: torch.Tensor, steps: int | None
                ) -> tuple[torch.Tensor, float, dict]:
        """(path (T+1, N, n) float64, seconds, info) of the (shielded) policy: all pairs as
        one batch, or up to `one_at_a_time` pairs one after the other where a single pair
        runs compiled (each path then ends where its pair stops, padded with its last
        configuration to the longest: what a batch gives a row that has stopped)."""
        n = q0.shape[0]
        if not 1 < n <= self.one_at_a_time or not self.one_pair_compiled:
            traj, elapsed, info = self._rollout(q0, g, steps)
            return traj.q.detach().cpu().double(), elapsed, info
        rows = [self._rollout(q0[i:i + 1], g[i:i + 1], steps) for i in range(n)]
        length = max(traj.q.shape[0] for traj, _, _ in rows)
        path = torch.cat([torch.cat([traj.q, traj.q[-1:].expand(length - traj.q.shape[0], 1, -1)])
                          for traj, _, _ in rows], dim=1).detach().cpu().double()
        info = rows[0][2] | {"steps": length - 1, "one_at_a_time": True}
        if self.shield:
            for key in ("shielded_steps", "shielded_pairs", "held_pairs"):
                info[key] = sum(i[key] for _, _, i in rows)
        return path, sum(t for _, t, _ in rows), info

    def _rollout(self, q0: torch.Tensor, g: torch.Tensor, steps: int | None):
        """(Trajectory, seconds, info) of the (shielded) policy on the batch."""
        from kin_train.rollout import rollout

        matmul = "float32" if self.matmul_auto and q0.shape[0] == 1 else self.matmul
        if self._mlp is not None:  # the actor itself, also under compiled_actor's wrapper
            self._mlp.matmul_dtype = None if matmul == "float32" else MATMUL_DTYPES[matmul]
        compile_time = 0.0
        if self.compile and q0.shape[0] not in self._warm:  # a one-off compile, timed apart
            import sys

            print(f"{self.name}: compiling the rollout for {q0.shape[0]} pairs (once per batch "
                  "size; minutes on a fresh machine, --no-compile runs eagerly)",
                  file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            rollout(self.policy, q0, g, steps=2, model=self.model32, shield=self.shield)
            compile_time = time.perf_counter() - t0
            self._warm.add(q0.shape[0])
        t0 = time.perf_counter()
        traj = rollout(self.policy, q0, g, steps=steps, model=self.model32, shield=self.shield,
                       until_still=True, until_within=self.handover)
        elapsed = time.perf_counter() - t0
        info = {"checkpoint": str(self.path), "steps": int(traj.q.shape[0] - 1),
                "compiled": self.compile, "compile_time_s": round(compile_time, 2),
                "policy_matmul": matmul, "shield": self.shield,
                "repulsion": self.repulsion}
        if self.shield:
            info |= {"shielded_steps": int(traj.shielded.sum()),
                     "shielded_pairs": int(traj.shielded.any(0).sum()),
                     "held_pairs": int(traj.held.sum())}
        return traj, elapsed, info

    def solve(self, q_start, goals) -> SolveResult:
        q0, g = self._inputs(q_start, goals)
        q_path, elapsed, info = self.rollout(q0, g, self.steps)
        iterations = torch.full((q0.shape[0],), q_path.shape[0] - 1, dtype=torch.long)
        return SolveResult(q_path, iterations, elapsed, batched=True, info=info)


@register
class ShieldedPolicySolver(PolicySolver):
    name = "policy+shield"
    description = ("the same rollout through kin_train.deploy.shield: a step that would leave the "
                   "valid set is shortened (1/2, 1/4, 1/8 of it) or not taken, and a row sent "
                   "back stays there")
    shield = True


@register
class RefinedPolicySolver(PolicySolver):
    name = "policy+refine"
    description = ("shielded policy (its collision repulsion off: the shield keeps every step "
                   "valid) for its first 60 steps (fewer once every pair is still or within 1 mm), "
                   "then kin_train.deploy.refine on the configurations it reached")
    shield = True
    repel = False
    handover = HANDOVER_M
    refine_iters: int | None = None
    # its rollout is 60 steps and its refinement batched: hybrid 7.7 against 8.5 ms a pair at
    # 32 pairs, 12.3 against 6.4 at 64
    one_at_a_time = 32

    def __init__(self, model64: KinematicModel, steps: int | None = None, **settings):
        super().__init__(model64, steps=REFINE_AFTER_STEPS if steps is None else steps,
                         **settings)

    def solve(self, q_start, goals) -> SolveResult:
        from kin_train.deploy.refine import refine

        q0, g = self._inputs(q_start, goals)
        q_path, elapsed, info = self.rollout(q0, g, self.steps)
        iterations = torch.full((q0.shape[0],), q_path.shape[0] - 1, dtype=torch.long)
        _, rinfo = refine(q_path[-1], g, self.model64, record_path=True,
                          max_iters=self.refine_iters)
        q_path = torch.cat([q_path, rinfo["path"][1:]])
        iterations = iterations + rinfo["iterations"]
        info |= {"policy_time_s": elapsed, "refine_time_s": rinfo["time_s"],
                 "refine": rinfo["config"],
                 "refine_invalid_start": int(rinfo["invalid_start"].sum())}
        return SolveResult(q_path, iterations, elapsed + rinfo["time_s"], batched=True,
                           info=info)


@register
class HybridSolver(RefinedPolicySolver):
    name = "hybrid"
    description = ("policy+refine with 4 refinement iterations, then for the pairs it leaves "
                   "over 1 mm (or invalid) goal configurations from the nearest of 32768 valid "
                   "postures (DLS), reached by a straight joint-space segment at the velocity "
                   "limits whose every step is checked, or by two through a via posture of the pool "
                   "where no straight one is valid (kin_train.deploy.fallback; the pool is "
                   "sampled once per solver, on first use, and reported apart)")
    refine_iters = HYBRID_REFINE_ITERS

    def __init__(self, model64: KinematicModel, **settings):
        from kin_train.deploy.fallback import ConfigurationPool

        super().__init__(model64, **settings)
        self.pool = ConfigurationPool(model64)  # sampled by the first query that needs it

    def solve(self, q_start, goals) -> SolveResult:
        from kin_train.deploy.fallback import with_fallback

        result = super().solve(q_start, goals)
        q0, g = self._inputs(q_start, goals)
        q_path, iterations, finfo = with_fallback(result.q_path, result.iterations, q0, g,
                                                  self.model64, self.pool)
        finfo["pool_setup_s"] = round(finfo["pool_setup_s"], 2)
        return SolveResult(q_path, iterations, result.solve_time_s + finfo["time_s"],
                           batched=True, info=result.info | {"fallback": finfo})


@register
class DLSSolver(Solver):
    name = "dls"
    description = ("(a) damped least squares on the 6 x n hand Jacobian, clipped to joint "
                   "limits; stability and collision ignored")

    def solve(self, q_start, goals) -> SolveResult:
        from kin_train.ik.dls import solve_dls

        return solve_dls(*self._inputs(q_start, goals), self.model64)


@register
class ConstrainedSolver(Solver):
    name = "constrained"
    description = ("(b) constrained IK: batched QP with linearised ZMP-margin and box-depth "
                   "constraints, line search that rejects violating steps")

    def solve(self, q_start, goals) -> SolveResult:
        from kin_train.ik.constrained import solve_constrained

        return solve_constrained(*self._inputs(q_start, goals), self.model64)


@register
class MinkSolver(Solver):
    name = "mink"
    description = ("(c) mink differential IK (daqp): hand, CoM and posture tasks; joint, "
                   "velocity and collision-avoidance limits on the same boxes; one pair at a "
                   "time")

    def __init__(self, model64: KinematicModel):
        super().__init__(model64)
        try:
            from kin_train.ik.mink_ik import MinkIK
        except ImportError as exc:  # pragma: no cover - mink is a project dependency
            raise RuntimeError(f"the mink baseline needs mujoco and mink ({exc})") from exc
        self.ik = MinkIK(model64)

    def solve(self, q_start, goals) -> SolveResult:
        return self.ik.solve(*self._inputs(q_start, goals))


@register
class RefineStartSolver(Solver):
    name = "refine-start"
    description = "kin_train.deploy.refine alone from q_start (its short iteration budget)"

    def solve(self, q_start, goals) -> SolveResult:
        from kin_train.deploy.refine import refine

        q0, g = self._inputs(q_start, goals)
        _, info = refine(q0, g, self.model64, record_path=True)
        return SolveResult(info["path"], info["iterations"], info["time_s"], batched=True,
                           info={"refine": info["config"]})


@register
class RefineNearGoalSolver(Solver):
    name = "refine-near-goal"
    description = ("kin_train.deploy.refine from goal configuration + N(0, sigma^2) joint noise "
                   "(valid draws): a stand-in for a policy's final states")

    def __init__(self, model64: KinematicModel, goal_configs: np.ndarray | None = None,
                 sigma: float = NEAR_GOAL_SIGMA, seed: int = 0):
        super().__init__(model64)
        if goal_configs is None:
            raise ValueError("refine-near-goal needs the goal configurations of the pairs")
        self.goal_configs = torch.as_tensor(np.asarray(goal_configs), dtype=torch.float64)
        self.sigma, self.seed = sigma, seed

    def solve(self, q_start, goals) -> SolveResult:
        from kin_train.deploy.refine import perturbed_valid, refine
        from kin_train.env import EnvConfig

        q0, g = self._inputs(q_start, goals)
        qg = self.goal_configs[:q0.shape[0]]
        gen = torch.Generator().manual_seed(self.seed)
        start = perturbed_valid(qg, self.sigma, self.model64, gen, EnvConfig().min_margin)
        start_err = (self.model64(start).hands - g).norm(dim=-1).amax(-1)
        _, rinfo = refine(start, g, self.model64, record_path=True)
        info = {"refine": rinfo["config"], "sigma_rad": self.sigma, "seed": self.seed,
                "start_error_mm_median": float(start_err.median()) * 1e3,
                "start_error_mm_p95": float(start_err.quantile(0.95)) * 1e3,
                "start_within_1cm": float((start_err < 0.01).double().mean())}
        return SolveResult(rinfo["path"], rinfo["iterations"], rinfo["time_s"], batched=True,
                           info=info)


POLICY_SOLVERS = tuple(name for name, cls in SOLVERS.items() if issubclass(cls, PolicySolver))
__all__ = ["SOLVERS", "POLICY_SOLVERS", "CheckpointError", "Solver", "make_solver", "register"]
