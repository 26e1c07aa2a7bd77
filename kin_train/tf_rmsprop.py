"""RMSProp as TensorFlow 1's `tf.train.RMSPropOptimizer` computes it (the paper's code base).

TensorFlow 1 (`tensorflow/python/training/rmsprop.py`, defaults decay 0.9, momentum 0,
epsilon 1e-10, centered False) differs from `torch.optim.RMSprop` (alpha 0.99, eps 1e-8) in
three ways beyond the defaults: the mean square starts at ones, not zeros, and epsilon is
added inside the square root:

    ms <- decay ms + (1 - decay) g^2,    ms_0 = 1
    w  <- w - lr g / sqrt(ms + epsilon)

With ms_0 = 1 the first steps are lr * g (plain gradient descent on small gradients) rather
than lr * sign(g) of a zero-started mean square; ms forgets its start with decay^k.
"""

from __future__ import annotations

import torch


class TFRMSprop(torch.optim.Optimizer):
    """`tf.train.RMSPropOptimizer(lr, decay, momentum=0, epsilon)` (see the module docstring)."""

    def __init__(self, params, lr: float = 1e-3, decay: float = 0.9, eps: float = 1e-10):
        if not lr > 0 or not 0.0 <= decay < 1.0 or not eps >= 0:
            raise ValueError(f"TFRMSprop: lr {lr}, decay {decay}, eps {eps} out of range")
        super().__init__(params, {"lr": lr, "decay": decay, "eps": eps})

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            lr, decay, eps = group["lr"], group["decay"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state[p]
                if not state:
                    state["ms"] = torch.ones_like(p)
                ms = state["ms"]
                ms.mul_(decay).addcmul_(p.grad, p.grad, value=1.0 - decay)
                p.addcdiv_(p.grad, (ms + eps).sqrt_(), value=-lr)
        return loss
