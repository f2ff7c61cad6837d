"""DSRL-NA steering the shared flow policy: the same method as methods/dsrl.py, with the flow's
noise-free Euler ODE (its own K steps) as the deterministic map from the steered noise to the chunk."""

from __future__ import annotations

import torch

from bench import EvalParts, register_method
from methods.dsrl import DSRL


@register_method("dsrl_flow")
class DSRLFlow(DSRL):
    policy_family = "flow"
    eval_sampler = "flow-ode"

    @torch.no_grad()
    def denoise(self, obs, noise):
        return self.base.sample(obs, init_noise=noise)[0]

    def eval_parts(self):
        return EvalParts(None, steer=self.steer)
