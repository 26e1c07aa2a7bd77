"""Sampling of valid configurations and reachable goal pairs (docs/design.md evaluation protocol).

A configuration is valid when its ZMP margin is at least `min_margin` and no checked
link-box pair overlaps. A goal pair is both hand positions of a valid configuration, so it is
reachable by construction.
"""

from __future__ import annotations

import torch

from kin_train.model import KinematicModel


def uniform_configurations(
    model: KinematicModel, n: int, generator: torch.Generator
) -> torch.Tensor:
    """`(n, n_joints)` configurations uniform within the joint limits (model dtype and device)."""
    u = torch.rand(n, model.lower.shape[0], generator=generator,
                   dtype=model.dtype, device=model.device)
    return model.lower + (model.upper - model.lower) * u


def sample_valid(
    model: KinematicModel,
    n: int,
    generator: torch.Generator,
    min_margin: float,
    max_rounds: int = 100,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rejection-sample `n` valid configurations.

    Returns q (n, n_joints), hands (n, 2, 3) and spine_top (n, 3), world frame. Not for hot paths:
    it synchronises with the host to count accepted samples.
    """
    qs, hands, spines, have = [], [], [], 0
    for _ in range(max_rounds):
        # twice what is missing (most robots accept over half), at least 256 (32 per row
        # asked below 8 rows: a rollout's one-row reset pool stays on the float path)
        q = uniform_configurations(model, max(2 * (n - have), min(256, 32 * n)), generator)
        with torch.no_grad():
            state = model.eager(q)
        ok = state.valid(min_margin)
        qs.append(q[ok])
        hands.append(state.hands[ok])
        spines.append(state.spine_top[ok])
        have += int(ok.sum())
        if have >= n:
            break
    else:
        raise RuntimeError(f"could not sample {n} valid configurations in {max_rounds} rounds: "
                           f"is min_margin={min_margin} m too large?")
    return torch.cat(qs)[:n], torch.cat(hands)[:n], torch.cat(spines)[:n]


def observation_statistics(
    model: KinematicModel, generator: torch.Generator, min_margin: float, n: int = 8192
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std `(n + 17,)` of observations of valid configurations with independent valid
    goal pairs (the distribution resets draw from). Flags keep mean 0, std 1."""
    from kin_train.observation import build_observation, obs_slices

    q, hands, spine = sample_valid(model, n, generator, min_margin)
    _, goals, _ = sample_valid(model, n, generator, min_margin)
    zero = torch.zeros(n, dtype=model.dtype, device=model.device)
    obs = build_observation(q, hands, goals, zero, zero, spine)
    mean, std = obs.mean(0), obs.std(0)
    for flag in ("collided", "unstable"):
        s = obs_slices(model.n_joints)[flag]
        mean[s], std[s] = 0.0, 1.0
    return mean, std
