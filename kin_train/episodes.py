"""Per-episode records of a vectorised env, for logs and progress."""

from __future__ import annotations

import torch


class EpisodeTracker:
    """Collects finished episodes from the env's info (one host sync per env step)."""

    def __init__(self) -> None:
        self.episodes = 0

    def collect(self, info: dict, terminated: torch.Tensor, truncated: torch.Tensor) -> list[dict]:
        done = terminated | truncated
        idx = done.nonzero().squeeze(-1)
        if idx.numel() == 0:
            return []
        dist = info["dist"][idx].detach().cpu().double()
        ret = info["episode_return"][idx].detach().cpu().double()
        length = info["episode_length"][idx].cpu()
        term = terminated[idx].cpu()
        collided = info["collided"][idx].cpu()
        reached = (info["reached"][idx].all(-1) & ~terminated[idx]).cpu()
        out = []
        for k in range(idx.numel()):
            self.episodes += 1
            out.append({
                "episode": self.episodes, "avg_reward": float(ret[k] / length[k]),
                "return": float(ret[k]), "length": int(length[k]),
                "err_left_mm": float(dist[k, 0] * 1e3), "err_right_mm": float(dist[k, 1] * 1e3),
                "terminated": bool(term[k]), "collided": bool(collided[k]),
                "success": bool(reached[k]),
            })
        return out
