"""Held-out validation during training, and keeping the best policy.

Gradient-trained reach policies can lose much of their accuracy within a few hundred updates
and regain it later (see the README's training curves), so the policy a run ships is the best
one on a fixed validation set, not simply the last. The validation pairs come from their own
seed, disjoint from the default evaluation set (seed 2026) and from training draws (the
trainer's generator).

A validation rolls 256 pairs out for 150 steps on the eager model, a few seconds a set of
weights on one core: done in the training loop it took a quarter of a run's time after the
compile. `ValidationWorker` runs it in a process of its own (the machine's other core), and
training goes on meanwhile.
"""

from __future__ import annotations

import queue
import traceback
import weakref
from collections import deque
from dataclasses import dataclass

import torch
import torch.multiprocessing as mp

from kin_train.goals import generate_goal_set
from kin_train.metrics import from_trajectory, success_summary
from kin_train.model import KinematicModel
from kin_train.rollout import rollout
from robot import RobotModel


@dataclass
class ValidationResult:
    updates: int
    success_1cm: float  # both hands within 1 cm at the end, no violating step
    success_2cm: float
    median_error_mm: float  # the worse hand's final error
    any_violation: float  # fraction of trajectories with an unstable or colliding step

    def row(self) -> dict:
        return dict(self.__dict__)


class Validator:
    """Rolls a policy out on `pairs` fixed held-out goal pairs (eager model: no compile for a
    new batch size; one validation of 256 pairs takes about a second)."""

    def __init__(self, robot: RobotModel, pairs: int, seed: int,
                 device: torch.device | str = "cpu"):
        goals = generate_goal_set(robot, pairs, seed)
        self.model = KinematicModel(robot, device=device, dtype=torch.float32)
        self.q_start = torch.as_tensor(goals["q_start"], dtype=torch.float32)
        self.goals = torch.as_tensor(goals["goals"], dtype=torch.float32)

    @torch.no_grad()
    def __call__(self, actor: torch.nn.Module, updates: int) -> ValidationResult:
        was_training = actor.training
        actor.eval()
        try:
            traj = rollout(actor, self.q_start, self.goals, model=self.model,
                           device=self.model.device)
        finally:
            actor.train(was_training)
        return ValidationResult(updates=updates, **success_summary(from_trajectory(traj)))


#: A validation job: the update it judges, the weights' name ("live", "ema"), and the policy
#: payload (`kin_train.policy.policy_payload`) of those weights.
Job = tuple[int, str, dict]


def _serve(robot: RobotModel, pairs: int, seed: int, device: str, jobs, results) -> None:
    """The worker process: validate each job's payload until a None job, answering
    (index, ValidationResult row) or (index, None, traceback)."""
    from kin_train.policy import policy_from_payload

    torch.set_num_threads(1)
    validator = Validator(robot, pairs, seed, device)
    while (job := jobs.get()) is not None:
        index, (updates, _, payload) = job
        try:
            actor = policy_from_payload(payload, robot=robot).actor
            results.put((index, validator(actor, updates).row(), None))
        except Exception:  # reported in the training process, which raises it
            results.put((index, None, traceback.format_exc()))


class ValidationWorker:
    """`Validator` in a worker process: `submit` hands it a job and returns at once;
    the worker judges the weights as the policy file runs them (`policy_from_payload`: with
    the actor's collision repulsion, which training leaves off);
    `collect` gives back the finished jobs in the order they were submitted, each with its
    `ValidationResult`. The results are those of `Validator(robot, pairs, seed, device)` in
    this process (tests: equal row for row)."""

    def __init__(self, robot: RobotModel, pairs: int, seed: int, device: str = "cpu"):
        ctx = mp.get_context("spawn")  # no fork of a process that holds compile workers
        self._jobs, self._results = ctx.Queue(), ctx.Queue()
        self._process = ctx.Process(target=_serve, daemon=True, name="validation",
                                    args=(robot, pairs, seed, str(device), self._jobs,
                                          self._results))
        self._process.start()
        # stops the worker when this object goes (a training run that raised), or on close()
        self._stop = weakref.finalize(self, _stop, self._process, self._jobs)
        self._pending: deque[Job] = deque()
        self._submitted = 0

    @property
    def pending(self) -> int:
        """Jobs submitted and not yet collected."""
        return len(self._pending)

    def submit(self, updates: int, weights: str, payload: dict) -> None:
        self._jobs.put((self._submitted, (updates, weights, payload)))
        self._pending.append((updates, weights, payload))
        self._submitted += 1

    def collect(self, keep: int | None = None) -> list[tuple[Job, ValidationResult]]:
        """The finished jobs, oldest first; with `keep`, wait until at most `keep` jobs are
        pending (0: all done). Raises RuntimeError if the worker failed or died. The worker
        answers its jobs one after the other, so answers come in submission order."""
        out = []
        while self._pending:
            wait = keep is not None and len(self._pending) > keep
            try:
                index, row, error = self._results.get(timeout=1.0 if wait else 0.0)
            except queue.Empty:
                if not wait:
                    return out
                if not self._process.is_alive():
                    raise RuntimeError("the validation worker died (exit code "
                                       f"{self._process.exitcode})") from None
                continue
            if error is not None:
                raise RuntimeError(f"validation failed in the worker:\n{error}")
            first = self._submitted - len(self._pending)
            if index != first:  # the worker's order is the contract the loop relies on
                raise RuntimeError(f"validation worker answered job {index}, expected {first}")
            out.append((self._pending.popleft(), ValidationResult(**row)))
        return out

    def close(self) -> None:
        self._stop()


def _stop(process, jobs) -> None:
    """End the worker: its None job, then terminate if it does not exit within 10 s."""
    if process.is_alive():
        jobs.put(None)
        process.join(timeout=10.0)
    if process.is_alive():
        process.terminate()
