"""RSM: reweighted score matching, as SDAC (Ma et al. 2025, "Efficient Online RL for Diffusion Policy")
trains it in its released code, here fine-tuning the shared diffusion checkpoint. The denoiser at a noised
current-policy chunk is regressed onto the candidate noises that would map it back, weighted by a softmax
of Q over the candidates:

    a   = best-of-N DDPM sample of the online policy at s, plus N(0, (noise_scale alpha)^2) noise
    x_t = sqrt(ab_t) a + sqrt(1 - ab_t) eps_1,                   t ~ U{0..K-1}
    for M candidates eps_2^j ~ N(0, I):  a^j = clip((x_t - sqrt(1 - ab_t) eps_2^j) / sqrt(ab_t), -1, 1)
    w^j = softmax_j(min_i Q_i(s, a^j) weight_scale / alpha)
    loss = mean over batch, candidates and elements of  w^j (eps_theta(x_t, t, s) - eps_2^j)^2

Double-Q critics over (s, executed chunk) learn by 1-step TD toward r + gamma min_i Qbar_i(s', a') (a' the
online policy's noised best-of-N chunk, no entropy term; truncations bootstrap). The policy steps, and both
targets (critics and an EMA copy of the denoiser) move, every `delay_update` updates. alpha scales the
exploration noise and the weights' temperature; it is learned every `alpha_every` updates toward the
entropy of that noise, -0.9 per executed action element. Rollouts act with the EMA policy, as the
reference does; so does evaluation, under the harness's DDPM (the reference's best-of-N at test time
would need the critics: docs/reference/methods.md lists this and every other deviation).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch

from bench import (
    EvalParts,
    OffPolicyMethod,
    QEnsemble,
    SamplerConfig,
    Temperature,
    combine_q,
    descend,
    polyak,
    register_method,
    td_target,
)


@dataclass(frozen=True)
class RSMConfig:
    # relax/algorithm/sdac.py with scripts/train_mujoco.py's values (SDAC trains from scratch on MuJoCo)
    n_envs: int = 5
    n_steps: int = 1  # chunk steps per env between update rounds: one vector step, then one update
    utd: float = 0.2  # one update per vector step of 5 envs
    batch_size: int = 256
    buffer_size: int = 1_000_000
    learning_starts: int = 30_000  # transitions before the first update
    warmup: str = "uniform"  # how they are collected: "uniform" random chunks (the reference) or "pretrained"
    lr: float = 3e-4  # critics, and the policy until lr_decay_begin
    lr_final: float = 3e-5  # the policy's rate, reached linearly between lr_decay_begin and lr_decay_end
    lr_decay_begin: int = 25_000  # updates
    lr_decay_end: int = 75_000
    gamma: float = 0.99  # per chunk step
    tau: float = 0.005
    delay_update: int = 2  # policy step and target updates every 2 updates
    reward_scale: float = 0.2
    n_critics: int = 2
    critic_dims: tuple[int, ...] = (256, 256, 256)
    critic_activation: str = "mish"
    particles: int = 32  # best-of-N chunks for acting and for a'
    candidates: int = 64  # reverse samples per noised chunk in the policy loss
    alpha_init: float = 5.0
    weight_scale: float = 5.0  # the weights' softmax reads Q x weight_scale / alpha (the code's constant 5)
    alpha_lr: float = 7e-3
    alpha_every: int = 250  # updates between temperature steps
    target_entropy_scale: float = 0.9  # target entropy: -scale per executed action element
    noise_scale: float = 0.1  # exploration std = noise_scale x alpha


@register_method("rsm")
class RSM(OffPolicyMethod):
    Config = RSMConfig
    policy_family = "diffusion"
    eval_sampler = "ddpm"
    transient = (*OffPolicyMethod.transient, "sampler")
    # The warm-up lasts as long as SAC's and DSRL's (uniform random chunks, as the reference's), and alpha
    # starts where the exploration std is the 0.1 that every diffusion fine-tuning rollout floors at.
    presets = {
        "manipulation": {"learning_starts": 6_004, "alpha_init": 1.0, "weight_scale": 1.0, "particles": 4, "utd": 0.05},
        "locomotion": {"learning_starts": 8_004, "alpha_init": 1.0, "weight_scale": 1.0, "particles": 4, "utd": 0.05},
        "toy": {"learning_starts": 32, "alpha_init": 1.0, "weight_scale": 50.0, "n_envs": 4, "utd": 0.01,
                "particles": 4},
    }
    config_ranges = {"utd": (1e-4, 100.0), "particles": (1, 1024), "candidates": (1, 4096), "weight_scale": (1e-6, 1e6),
                     "alpha_init": (1e-6, 1e3), "delay_update": (1, 10_000), "alpha_every": (1, 10**9)}
    config_choices = {"warmup": ("uniform", "pretrained")}

    def __init__(self, cfg: RSMConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        H, Da = self.actor.shape
        self.n_exec = ctx.policy_spec.act_steps * Da
        # the EMA policy the rollouts and evaluation act with (moved by Polyak averaging, never by a gradient)
        self.target_net = copy.deepcopy(self.actor.net)
        self.critic = QEnsemble(ctx.policy_spec.obs_dim, self.n_exec, cfg.n_critics, cfg.critic_dims,
                                cfg.critic_activation)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.temperature = Temperature(cfg.alpha_init)
        self.actor_opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam(self.temperature.parameters(), lr=cfg.alpha_lr)
        self.sampler = SamplerConfig("ddpm", min_sampling_std=0.0)  # the natural DDPM posterior std
        self.start_replay((ctx.policy_spec.act_steps, Da))

    def executed(self, chunk: torch.Tensor) -> torch.Tensor:
        return chunk[:, : self.ctx.policy_spec.act_steps].flatten(1)

    def best_of(self, obs: torch.Tensor, net: torch.nn.Module | None, n: int | None = None) -> torch.Tensor:
        """obs (B, obs_dim) -> the chunk (B, H, Da) of n (default `particles`) DDPM samples (of `net`, or the
        online denoiser) with the highest min_i Q_i, plus the exploration noise, clipped to [-1, 1]."""
        B, N = obs.shape[0], n or self.cfg.particles
        wide = obs.repeat_interleave(N, 0)
        frozen = {"frozen": net, "n_frozen": self.actor.K} if net is not None else {}
        chunks = self.actor.sample(wide, self.sampler, train=True, generator=self.ctx.generator,
                                   record_logprob=False, **frozen).actions
        if N == 1:  # nothing to choose (the warm-up): no critic pass
            best = chunks
        else:
            q = combine_q(self.critic(wide, self.executed(chunks))).view(B, N)
            best = chunks.view(B, N, *chunks.shape[1:])[torch.arange(B), q.argmax(1)]
        noise = torch.randn(best.shape, generator=self.ctx.generator) * (self.cfg.noise_scale * self.temperature.alpha)
        return (best + noise).clamp(-1.0, 1.0)

    @torch.no_grad()
    def explore_step(self, obs):
        chunk = self.best_of(obs, self.target_net)
        return chunk, chunk[:, : self.ctx.policy_spec.act_steps]

    @torch.no_grad()
    def warmup_step(self, obs):
        """Uniform random chunks over the action box (the reference), or the pretrained policy itself: one
        sample each, no choice by the critics, which know nothing yet."""
        if self.cfg.warmup == "uniform":
            chunk = torch.rand(obs.shape[0], *self.actor.shape, generator=self.ctx.generator) * 2 - 1
        else:
            chunk = self.best_of(obs, self.target_net, n=1)
        return chunk, chunk[:, : self.ctx.policy_spec.act_steps]

    def eval_parts(self) -> EvalParts:
        return EvalParts(self.eval_sampler_config(), frozen=self.target_net, n_frozen=self.actor.K)

    def policy_lr(self) -> float:
        """The policy's learning rate at this update: lr, then linear to lr_final over the decay window."""
        cfg = self.cfg
        done = min(max(self.updates - cfg.lr_decay_begin, 0) / max(cfg.lr_decay_end - cfg.lr_decay_begin, 1), 1.0)
        return cfg.lr + (cfg.lr_final - cfg.lr) * done

    def update(self, b):
        """Every loss from the networks as they were before this update (as the reference's one jitted step)."""
        cfg = self.cfg
        alpha = self.temperature.alpha
        policy_turn = self.updates % cfg.delay_update == 0  # the reference computes the policy loss every
        with torch.no_grad():  # update and applies it on these; it is computed only where applied here
            next_q = combine_q(self.critic_target(b.next_obs, self.executed(self.best_of(b.next_obs, None))))
            y = td_target(b.reward, b.terminated, cfg.gamma, next_q)
            chunk = self.best_of(b.obs, None) if policy_turn else None  # the current policy's sample
        actor_loss = self.reweighted_loss(b.obs, chunk, alpha) if policy_turn else None
        q = self.critic(b.obs, b.act.flatten(1))
        critic_loss = ((q - y) ** 2).mean(-1).sum()  # one MSE per critic, each its own gradient
        stats = {"critic_loss": descend(critic_loss, self.critic_opt), "q": q.mean().item(),
                 "alpha": alpha.item(), "actor_loss": 0.0}
        if policy_turn:
            for group in self.actor_opt.param_groups:
                group["lr"] = self.policy_lr()
            stats["actor_loss"] = descend(actor_loss, self.actor_opt)
            polyak(self.critic_target, self.critic, cfg.tau)
            polyak(self.target_net, self.actor.net, cfg.tau)
        if self.updates % cfg.alpha_every == 0:
            d = self.n_exec  # the entropy of the exploration noise, per executed element
            noise_entropy = 0.5 * d * math.log(2 * math.pi * math.e * (cfg.noise_scale * alpha.item()) ** 2)
            alpha_loss = self.temperature.loss(torch.tensor(-noise_entropy), -cfg.target_entropy_scale * d)
            descend(alpha_loss, self.alpha_opt)
        return stats

    def candidates(self, chunk: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Noise chunks (B, H, Da) to a random step and draw the candidates of each row ->
        (t (B,), x_t (B, H, Da), eps2 (B*M, H, Da), candidates (B*M, H, Da) in the action box); row i's
        M candidates are rows i*M .. i*M + M - 1 (drawn from the trial's generator in this order)."""
        M, gen = self.cfg.candidates, self.ctx.generator
        t = torch.randint(0, self.actor.K, (chunk.shape[0],), generator=gen)
        ab = self.actor.alphas_cumprod[t].view(-1, 1, 1)
        x_t = ab.sqrt() * chunk + (1 - ab).sqrt() * torch.randn(chunk.shape, generator=gen)
        x_wide, ab_wide = x_t.repeat_interleave(M, 0), ab.repeat_interleave(M, 0)
        eps2 = torch.randn(x_wide.shape, generator=gen)
        with torch.no_grad():
            cand = ((x_wide - (1 - ab_wide).sqrt() * eps2) / ab_wide.sqrt()).clamp(-1.0, 1.0)
        return t, x_t, eps2, cand

    def reweighted_loss(self, obs: torch.Tensor, chunk: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """The RSM loss at obs (B, obs_dim) for current-policy chunks (B, H, Da) (see the module doc)."""
        B, M = obs.shape[0], self.cfg.candidates
        t, x_t, eps2, cand = self.candidates(chunk)
        obs_wide = obs.repeat_interleave(M, 0)
        with torch.no_grad():
            score = combine_q(self.critic(obs_wide, self.executed(cand))) * (self.cfg.weight_scale / alpha)
            w = torch.softmax(score.view(B, M), 1).view(-1, 1, 1)
        # the M copies of a row share x_t, t and s, so the denoiser runs once per row (the reference runs it
        # on every copy: the same values and gradient, M times the work)
        eps_pred = self.actor.eps(x_t, t, obs).repeat_interleave(M, 0)
        return (w * (eps_pred - eps2) ** 2).mean()
