"""Real-time chunking: inpaint a chunk's first actions during flow sampling (Black et al., 2025).

While chunk k+1 is being sampled, the robot keeps executing chunk k; the first d = delay actions
of chunk k+1 will be executed before it arrives, so they must equal what chunk k already commits
to, and the rest of the overlap should stay close to it for a smooth switch. "Real-Time Execution
of Action Chunking Flow Policies" does this training-free, with pseudo-inverse guidance (PiGDM)
on every Euler step, pulling the predicted clean chunk toward a target Y under a soft mask W.

Derivation in this model's time convention (lap/model/flow.py: x_t = t * noise + (1 - t) * data,
v = noise - data, t from 1 to 0, x <- x - v / N). The paper's time is tau = 1 - t and its
velocity v' = -v, so its predicted clean chunk A^1 = A^tau + (1 - tau) v' is ours
A_hat = x - t * v. The paper corrects

    v' <- v' + min(beta, (1 - tau) / (tau * r^2)) * e^T dA^1/dA^tau,   r^2 = (1 - tau)^2 / (tau^2 + (1 - tau)^2)

with e = (Y - A^1) * W. Substituting tau = 1 - t and v' = -v:

    v <- v - c(t) * g,   g = e^T dA_hat/dx  (a vector-Jacobian product),
    c(t) = min(beta, ((1 - t)^2 + t^2) / (t (1 - t)))

c is symmetric in t and 1 - t, so it reads the same in both conventions; it is infinite at
t = 1 (the first step, pure noise), where beta clips it (paper: beta = 5).

Legend: B batch, A actions (horizon H), D action dim.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch
from torch import Tensor

DEFAULT_BETA = 5.0
"""The guidance clip beta of the paper: c(t) is at most this (serve.rtc_beta and evaluate.closed_loop.rtc_beta
default to it)."""


@dataclasses.dataclass(frozen=True)
class FlowGuide:
    """What sample_actions inpaints: target chunk Y [B, A, D] (normalized), weights W [B, A], clip beta."""

    target_BAD: Tensor
    weight_BA: Tensor
    beta: float = DEFAULT_BETA

    def __post_init__(self) -> None:
        if self.target_BAD.ndim != 3 or self.weight_BA.shape != self.target_BAD.shape[:2]:
            raise ValueError(
                f"FlowGuide: target [B, A, D] and weight [B, A] needed, got "
                f"{tuple(self.target_BAD.shape)} and {tuple(self.weight_BA.shape)}"
            )
        if self.beta < 0:
            raise ValueError(f"FlowGuide: beta must be >= 0, got {self.beta}")


def guidance_weight(t: float, beta: float) -> float:
    """c(t) = min(beta, ((1 - t)^2 + t^2) / (t (1 - t))), beta at the ends t = 0 and t = 1 (module docstring)."""
    if t <= 0.0 or t >= 1.0:
        return float(beta)
    return min(float(beta), ((1.0 - t) ** 2 + t**2) / (t * (1.0 - t)))


def soft_mask(horizon: int, delay: int, overlap: int) -> Tensor:
    """W [A] of the paper (eq. 5): 1 on the first `delay` actions, exponential decay over the rest of
    the `overlap` actions the previous chunk still covers, 0 beyond.

    With c_i = (overlap - i) / (overlap - delay + 1), W_i = c_i (e^{c_i} - 1) / (e - 1) for delay <= i < overlap.
    """
    if not 0 <= delay <= overlap <= horizon:
        raise ValueError(f"soft_mask: need 0 <= delay ({delay}) <= overlap ({overlap}) <= horizon ({horizon})")
    i = torch.arange(horizon, dtype=torch.float32)
    c = (overlap - i) / (overlap - delay + 1)
    decay = c * torch.expm1(c) / (math.e - 1.0)
    return torch.where(i < delay, torch.ones_like(i), torch.where(i < overlap, decay, torch.zeros_like(i)))


def guided_velocity(velocity: Callable[[Tensor], Tensor], x_BAD: Tensor, t: float, guide: FlowGuide) -> Tensor:
    """v - c(t) * (e^T dA_hat/dx) with A_hat = x - t v and e = (Y - A_hat) W: the PiGDM-corrected velocity."""
    with torch.enable_grad():
        x = x_BAD.detach().requires_grad_(True)
        v_BAD = velocity(x)
        clean_BAD = x - t * v_BAD
        error_BAD = (guide.target_BAD.to(clean_BAD) - clean_BAD) * guide.weight_BA.to(clean_BAD)[..., None]
        (vjp_BAD,) = torch.autograd.grad(clean_BAD, x, grad_outputs=error_BAD.detach())
    return v_BAD.detach() - guidance_weight(t, guide.beta) * vjp_BAD
