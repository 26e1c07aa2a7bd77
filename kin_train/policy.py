"""The policy contract (docs/design.md, Checkpoint): save and load a policy that is enough to act.

A policy file holds the actor weights (normaliser included), the actor spec, the training
configuration that produced it, the observation layout version and the robot description hash.
Loading it against another robot or layout fails with a clear message. Writes are atomic.
This module is what `dyn_test` and evaluation import; it has no training code.
"""

from __future__ import annotations

import io
import itertools
import json
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from kin_train.networks import ActorSpec, MLPActor, build_actor
from kin_train.observation import OBS_LAYOUT_VERSION, obs_dim
from kin_train.outputs import replace_together, strict_json
from robot import DEFAULT_ROBOT, RobotDescriptionError, RobotModel, load_robot

POLICY_FORMAT = "humanoid-multi-ik/policy/v1"
PACKAGE_POLICY_DIR = Path(__file__).with_name("policies")
RUNS_DIR = Path("runs")


class CheckpointError(RuntimeError):
    """A checkpoint or policy file is missing, corrupt or made for another robot/layout."""


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` via a temporary file in the same folder and a rename
    (kin_train.outputs; a failed write raises OutputError and leaves `path` as it was)."""
    replace_together({Path(path): data})


def atomic_torch_save(obj: Any, path: Path | str) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def json_bytes(obj: Any) -> bytes:
    """Strict JSON (non-finite floats as null, no NaN/Infinity tokens), indented, sorted."""
    return (strict_json(obj, indent=2, sort_keys=True) + "\n").encode()


def atomic_write_json(path: Path | str, obj: Any) -> None:
    atomic_write_bytes(path, json_bytes(obj))


def safe_torch_load(path: Path | str, what: str = "checkpoint") -> dict:
    """torch.load of tensors and plain data only (`weights_only=True`: nothing in the file
    runs), with errors that name the file instead of a traceback from inside torch. A file
    whose pickle refers to anything else (a class, a function such as os.system) is refused
    before it is called. Policy files and checkpoints hold only dicts, lists, str, int,
    float, bool, None and tensors (RNG states are byte tensors)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} {path} not found")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL (\S+)", str(exc))
        if found is None:  # random bytes, or a pickle of opcodes torch does not accept
            op = re.search(r"Unsupported (operand|class) \S+", str(exc))
            why = op[0] if op else "rejected by the weights-only loader"
            raise CheckpointError(f"{what} {path} is corrupt or not a torch file of tensors and "
                                  f"plain data ({why}); nothing in it was run") from exc
        raise CheckpointError(f"{what} {path} refused: loading it would call `{found[1]}`, "
                              "and only tensors and plain data are loaded (policy files and "
                              "checkpoints need nothing else; do not use files from an "
                              "untrusted source)") from exc
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [""])[0].split(". ")[0][:160]
        raise CheckpointError(f"{what} {path} is truncated or corrupt ({type(exc).__name__}: "
                              f"{first})") from exc
    if not isinstance(obj, dict):
        raise CheckpointError(f"{what} {path} does not hold a dictionary")
    return obj


def _first_line(exc: BaseException, limit: int = 160) -> str:
    return (str(exc).strip().splitlines() or [""])[0][:limit]


def state_mismatch(expected: Any, got: Any, where: str = "") -> str | None:
    """The first structural difference between a state dict this code builds (`expected`,
    nested dicts, lists and tensors) and one read from a file (`got`): a missing or an
    unexpected key, or a tensor of another shape, e.g. "actor_state.net.0.weight is
    (256, 30) in the file, (128, 30) here"; None when they fit (values are not compared)."""
    name = where.rstrip(".") or "the state"
    if isinstance(expected, Mapping):
        if not isinstance(got, Mapping):
            return f"{name} is a {type(got).__name__} in the file, a dictionary here"
        missing = [k for k in expected if k not in got]
        if missing:
            return f"{where}{missing[0]} is missing from the file"
        extra = [k for k in got if k not in expected]
        if extra:
            return f"{where}{extra[0]} in the file is unknown here"
        for k in expected:
            found = state_mismatch(expected[k], got[k], f"{where}{k}.")
            if found is not None:
                return found
        return None
    if isinstance(expected, torch.Tensor):
        if not isinstance(got, torch.Tensor):
            return f"{name} is a {type(got).__name__} in the file, a tensor here"
        if got.shape != expected.shape:
            return f"{name} is {tuple(got.shape)} in the file, {tuple(expected.shape)} here"
        return None
    if isinstance(expected, (list, tuple)) and expected and isinstance(got, (list, tuple)):
        if len(got) != len(expected):
            return f"{name} has {len(got)} entries in the file, {len(expected)} here"
        for i, (e, g) in enumerate(zip(expected, got)):
            found = state_mismatch(e, g, f"{where}{i}.")
            if found is not None:
                return found
    return None


def policy_payload(actor: torch.nn.Module, spec: ActorSpec, config: dict,
                   robot: RobotModel) -> dict:
    """The policy part of a checkpoint (docs/design.md contract)."""
    return {
        "format": POLICY_FORMAT,
        "actor_spec": spec.to_dict(),
        "actor_state": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},
        "config": config,
        "obs_layout_version": OBS_LAYOUT_VERSION,
        "obs_dim": obs_dim(robot.n),
        "act_dim": robot.n,
        "robot": robot.name,
        "robot_hash": robot.hash,
    }


def save_policy(path: Path | str, actor: torch.nn.Module, spec: ActorSpec, config: dict,
                robot: RobotModel) -> None:
    atomic_torch_save(policy_payload(actor, spec, config, robot), path)


class Policy:
    """A loaded actor of `robot`: `policy(obs (N, n + 17)) -> action (N, n)` in [-1, 1], greedy
    (eval mode, no gradients), on the device and dtype of `obs`."""

    def __init__(self, actor: torch.nn.Module, spec: ActorSpec, config: dict, path: Path | None,
                 robot: RobotModel):
        self.actor = actor.eval()
        self.spec, self.config, self.path, self.robot = spec, config, path, robot
        first = next(itertools.chain(actor.parameters(), actor.buffers()), None)
        # the device and dtype the actor's inputs are cast to (Policy.to changes both)
        self.device = first.device if first is not None else torch.device("cpu")
        self.dtype = first.dtype if first is not None else torch.float32

    def to(self, device: torch.device | str, dtype: torch.dtype = torch.float32) -> Policy:
        device = torch.device(device)
        if (device, dtype) != (self.device, self.dtype):  # every rollout calls it
            self.actor.to(device=device, dtype=dtype)
            self.device, self.dtype = device, dtype
        return self

    def set_matmul_dtype(self, dtype: torch.dtype | None) -> Policy:
        """Run the MLP actor's layers under autocast to `dtype` (torch.bfloat16: several
        times faster matmuls on CPUs with AMX / AVX-512 BF16); the normaliser, the reach and
        DLS features and the output stay in the policy's dtype. None: off."""
        if not isinstance(self.actor, MLPActor):
            raise ValueError("a matmul dtype is only supported for the MLP actor, not "
                             f"{type(self.actor).__name__}")
        self.actor.matmul_dtype = dtype
        return self

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs.to(self.device, self.dtype)).to(obs.dtype)


def policy_from_payload(payload: dict, path: Path | None = None,
                        robot: RobotModel | str | Path | None = None) -> Policy:
    """Validate a policy payload and build the Policy for `robot` (default: the robot the
    payload names, from robot/configs/)."""
    where = f"policy {path}" if path else "policy"
    if not isinstance(payload, dict):
        raise CheckpointError(f"{where}: not a policy file (its policy entry is a "
                              f"{type(payload).__name__}, not a dictionary)")
    if payload.get("format") != POLICY_FORMAT:
        raise CheckpointError(f"{where}: not a policy file (format {payload.get('format')!r}, "
                              f"expected {POLICY_FORMAT!r})")
    if payload.get("obs_layout_version") != OBS_LAYOUT_VERSION:
        raise CheckpointError(f"{where}: made for observation layout "
                              f"v{payload.get('obs_layout_version')}, this code uses "
                              f"v{OBS_LAYOUT_VERSION}")
    name = str(payload.get("robot", DEFAULT_ROBOT))
    try:
        robot = load_robot(name if robot is None else robot)
    except RobotDescriptionError as exc:
        raise CheckpointError(f"{where}: made for robot {name!r}, which cannot be loaded "
                              f"({exc}); pass its config with --robot") from exc
    if payload.get("robot_hash") != robot.hash:
        raise CheckpointError(f"{where}: made for robot {name!r} with description hash "
                              f"{str(payload.get('robot_hash'))[:12]}…, but {robot.name!r} "
                              f"here hashes {robot.hash[:12]}… (another robot, or its URDF or "
                              "config changed); retrain it for this robot")
    for key in ("actor_spec", "actor_state"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"{where}: not a usable policy file (it has no {key} "
                                  "dictionary)")
    try:
        spec = ActorSpec.from_dict(payload["actor_spec"])
        actor = build_actor(spec, robot)
    except Exception as exc:
        raise CheckpointError(f"{where}: its actor_spec does not describe an actor "
                              f"({type(exc).__name__}: {_first_line(exc)})") from exc
    mismatch = state_mismatch(actor.state_dict(), payload["actor_state"], "actor_state.")
    if mismatch is not None:
        raise CheckpointError(f"{where}: actor weights do not fit its spec ({mismatch})")
    try:
        actor.load_state_dict(payload["actor_state"])
    except Exception as exc:
        raise CheckpointError(f"{where}: actor weights do not fit its spec "
                              f"({type(exc).__name__}: {_first_line(exc)})") from exc
    from kin_train import aot

    aot.attach_actor(actor)  # its compiled step for one observation, if one was built
    return Policy(actor, spec, payload.get("config", {}), path, robot)


def load_policy(path: Path | str, robot: RobotModel | str | Path | None = None) -> Policy:
    """Load a policy from a policy file or from a training checkpoint (its `policy` entry),
    for `robot` (default: the robot the file names)."""
    path = Path(path)
    obj = safe_torch_load(path, "policy")
    payload = obj.get("policy", obj)  # a full training checkpoint nests it
    return policy_from_payload(payload, path, robot)


def shipped_policy(robot_name: str) -> Path:
    """Where the shipped policy of a robot lives (kin_train/policies/<robot>.pt)."""
    return PACKAGE_POLICY_DIR / f"{robot_name}.pt"


def default_policy_path(robot: RobotModel | str = DEFAULT_ROBOT) -> Path:
    """The robot's shipped policy if present, else the newest `runs/*/policy.pt` made for it."""
    name = robot.name if isinstance(robot, RobotModel) else load_robot(robot).name
    if shipped_policy(name).is_file():
        return shipped_policy(name)
    runs = sorted(RUNS_DIR.glob("*/policy.pt"), key=lambda p: p.stat().st_mtime)
    for run in reversed(runs):
        sidecar = run.with_name("summary.json")
        made_for = DEFAULT_ROBOT
        if sidecar.is_file():
            try:
                made_for = json.loads(sidecar.read_text()).get("robot", DEFAULT_ROBOT)
            except (OSError, ValueError):
                continue
        if made_for == name:
            return run
    raise CheckpointError(f"no policy for robot {name!r}: none is shipped at "
                          f"{shipped_policy(name)} and no runs/*/policy.pt was made for it; "
                          f"train one with `make train ROBOT={name}`")
