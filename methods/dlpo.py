"""DLPO (Chen et al. 2024): policy gradient over denoising steps plus the diffusion (denoising) loss
as a regularizer toward the demonstration manifold.

Each iteration: n_groups initial states x G episodes with a stochastic sampler (per-step Gaussian
log-probs stored at rollout). Each episode's score becomes an advantage, normalized within its
initial-state group (`adv_norm = "group"`) or over the whole batch (`"batch"`, DDPO's per-batch
form), and is broadcast to every env step and every denoising step of the episode.

`penalty_mode = "additive"` (default, our reading of the authors' code):
    loss = mean_pairs PG(alpha * A) + demo_coef * DiffusionPolicy.bc_loss(demo batch)
where PG is PPO clip on r = exp(logp_theta - logp_old) (`pg = "ppo"`) or REINFORCE -A logp_theta
(`pg = "reinforce"`), over (env step, denoising step) pairs, and the demo term is exactly the
pretraining loss: MSE(eps, eps_theta(sqrt(ab_k) a0 + sqrt(1 - ab_k) eps, k, s)), k uniform, on a fresh
random batch of demo chunks (chunked with the policy's horizon, normalized with the trial's
normalizer) per minibatch. demo_coef is the paper's beta; 0 is plain DDPO.
`penalty_mode = "reward_shaping"` (the paper's description): no demo term; the log-prob of the pair
(sample, step j at timestep k) is weighted by w = alpha * A - demo_coef * pen, where, without gradient,
eps~ ~ N(0, I), a~^k = sqrt(ab_k) a^0 + sqrt(1 - ab_k) eps~ re-noises the policy's own executed chunk a^0
and pen = mean over the chunk's elements of (eps~ - eps_theta(a~^k, k, s))^2 (the per-sample
denoising loss; a squared norm, averaged over elements so that it has bc_loss's scale). Fresh eps~ per
pair and epoch, evaluated with the current parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from bench import GroupPGMethod, SamplerConfig, chain_step_loss, demo_tensors, get_demos, register_method, split_demos


@dataclass(frozen=True)
class DLPOConfig:
    n_groups: int = 8  # initial states per iteration
    group_size: int = 8  # episodes per initial state
    sampler: Literal["ddpm", "ddim", "sde"] = "ddpm"  # the evaluation sampler, with the std floors below
    sampler_steps: int | None = None  # None = K (ddpm needs K)
    eta: float = 1.0  # ddim only
    adv_norm: Literal["group", "batch"] = "group"  # (r - mean) / std within the initial-state group or the batch
    adv_clip: float = 5.0
    score: Literal["auto", "return", "success", "success+return"] = "auto"  # auto: the suite's score rule
    pg: Literal["ppo", "reinforce"] = "ppo"
    clip: float = 0.01  # PPO clip; matches the mean log-prob reduction (~0.2 with "sum")
    logprob_reduce: Literal["mean", "sum"] = "mean"
    ddim_eps: Literal["from_x0", "raw"] = "from_x0"  # DDIM direction term: noise implied by the clamped x0 (DPPO)
    alpha: float = 1.0  # weight of the reward (policy-gradient) term; the paper's alpha = 1
    demo_coef: float = 0.01  # the paper's beta, weight of the denoising term (paper: 1; docs/reference/methods.md)
    penalty_mode: Literal["additive", "reward_shaping"] = "additive"
    bc_batch_size: int = 256  # demo chunks per minibatch for the additive denoising term
    actor_lr: float = 1e-4
    update_epochs: int = 2
    batch_size: int = 4096  # (env step, denoising step) pairs per minibatch
    max_grad_norm: float | None = 1.0
    min_sampling_std: float = 0.1
    min_logprob_std: float = 0.1


def batch_advantages(scores: np.ndarray, clip: float, eps: float = 1e-8) -> np.ndarray:
    """scores (n_groups, G) -> (r - mean_batch) / (std_batch + eps), clipped; all zero if constant."""
    c = scores - scores.mean()
    return np.clip(c / (scores.std() + eps), -clip, clip) if np.abs(c).max() > 1e-12 else np.zeros_like(c)


@register_method("dlpo")
class DLPO(GroupPGMethod):
    Config = DLPOConfig
    transient = (*GroupPGMethod.transient, "demos")  # the training split of the cached demos
    hash_aliases = {"demo_coef": "beta"}  # first published as `beta` (the paper's name): trial ids keep it
    later_defaults = {"ddim_eps": "from_x0"}  # added later; its default ddpm sampler never reads it
    policy_family = "diffusion"
    def __init__(self, cfg: DLPOConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        self.sampler = SamplerConfig(cfg.sampler, cfg.sampler_steps, cfg.eta, cfg.min_sampling_std,
                                     cfg.min_logprob_std, logprob_reduce=cfg.logprob_reduce,
                                     ddim_eps=cfg.ddim_eps)
        self.ts = self.actor.timesteps(self.sampler)
        self.opt = torch.optim.Adam(self.actor.net.parameters(), lr=cfg.actor_lr)
        # (obs, chunks) of the demonstrations, kept in a tuple: derived data, not checkpointed state
        self.demos = self.load_demos() if cfg.penalty_mode == "additive" and cfg.demo_coef > 0 else None
        self.start_groups()

    def load_demos(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The training part of the trial's demonstrations: the episodes behaviour cloning trained on
        (its held-out episodes stay held out), chunked and normalized exactly as pretraining does
        (`bench.pretrain.demo_tensors`, the policy-facing spec: its horizon and observation history):
        obs (N, obs_dim), chunks (N, Ta, Da)."""
        ctx = self.ctx
        episodes, _ = get_demos(ctx.suite, ctx.task, ctx.budget.demo_episodes, ctx.pretrain_config)
        train, _ = split_demos(episodes, ctx.pretrain_holdout, ctx.pretrain_seed)
        return demo_tensors(train, ctx.policy_spec, ctx.normalizer)

    # --- loss pieces ------------------------------------------------------------------------
    def demo_loss(self, generator: torch.Generator) -> torch.Tensor:
        """DiffusionPolicy.bc_loss on a random batch of demo chunks (indices, then k and eps, drawn
        from `generator`)."""
        obs, chunks = self.demos
        idx = torch.randint(0, len(obs), (min(self.cfg.bc_batch_size, len(obs)),), generator=generator)
        return self.actor.bc_loss(obs[idx], chunks[idx], generator)

    @torch.no_grad()
    def shaping_penalty(self, obs, a0, j, generator: torch.Generator) -> torch.Tensor:
        """(B,) mean over elements of (eps~ - eps_theta(sqrt(ab_k) a0 + sqrt(1 - ab_k) eps~, k, s))^2,
        k = the timestep of sampler step j (the step whose log-prob it weights)."""
        k = self.ts[j]
        noise = torch.randn(a0.shape, generator=generator)
        ab = self.actor.alphas_cumprod[k].view(-1, 1, 1)
        xk = torch.sqrt(ab) * a0 + torch.sqrt(1 - ab) * noise
        return ((self.actor.eps(xk, k, obs) - noise) ** 2).mean(dim=(1, 2))

    def loss(self, obs, x, x_next, j, old_logp, adv, a0=None, generator: torch.Generator | None = None):
        """Loss of one minibatch of (sample, sampler step j) pairs. obs (B, obs_dim); x, x_next (B, Ta, Da)
        the stored transition; old_logp (B,); adv (B,) episode advantages; a0 (B, Ta, Da) the executed
        chunk (reward_shaping only). -> (loss, stats)."""
        cfg, gen = self.cfg, generator or self.ctx.generator
        w = cfg.alpha * adv
        stats = {"penalty": 0.0, "bc_loss": 0.0}
        if cfg.penalty_mode == "reward_shaping" and cfg.demo_coef > 0:
            pen = self.shaping_penalty(obs, a0, j, gen)
            w = w - cfg.demo_coef * pen
            stats["penalty"] = pen.mean().item()
        if cfg.pg == "ppo":
            loss, st = chain_step_loss(self.actor, self.sampler, obs, x, x_next, j, old_logp, w, cfg.clip, self.ts)
            st.pop("kl_ref")
        else:
            new_logp, _, _ = self.actor.step_logprob(obs, x, x_next, j, self.sampler, timesteps=self.ts)
            loss = -(w * new_logp).mean()
            with torch.no_grad():
                log_ratio = new_logp - old_logp
                kl = ((log_ratio.exp() - 1) - log_ratio).mean().item()
            st = {"pg_loss": loss.item(), "approx_kl": kl, "clipfrac": 0.0}
        if self.demos is not None:
            bc = self.demo_loss(gen)
            loss = loss + cfg.demo_coef * bc
            stats["bc_loss"] = bc.item()
        return loss, {**st, **stats}

    def empty_update_loss(self):
        """Every group degenerate: no policy-gradient item, but DLPO's denoising term does not depend on
        the rewards, so it still takes its step (once per epoch)."""
        if self.demos is None:
            return None
        bc = self.demo_loss(self.ctx.generator)
        return self.cfg.demo_coef * bc, {"pg_loss": 0.0, "approx_kl": 0.0, "clipfrac": 0.0, "penalty": 0.0,
                                         "bc_loss": bc.item()}

    # --- the sampler, the update items and their loss (the loop is bench.grouppg's) ----------
    def group_policy_fn(self, obs):
        out = self.actor.sample(obs, self.sampler, generator=self.ctx.generator, timesteps=self.ts)
        return out.actions, {"actions": out.actions, "chain": out.chain, "logprob": out.logprob}

    def advantage_mode(self):
        return "std" if self.cfg.adv_norm == "group" else "none"  # batch: recomputed from the scores

    def adjust_advantages(self, batch):
        if self.cfg.adv_norm == "batch":
            adv = batch_advantages(batch.scores, self.cfg.adv_clip)  # (n_active, G): groups that ran
            batch.advantages = np.concatenate([adv, np.zeros((len(batch.advantages) - len(adv), adv.shape[1]))])

    def prepare_update(self, batch):
        """(sample, sampler step) pairs over every step; in additive mode only samples with non-zero
        advantage (they carry no reward signal)."""
        obs, adv, chain, old_logp = batch.real_steps("chain", "logprob")  # chain (M, S + 1, Ta, Da)
        if self.cfg.penalty_mode == "additive":
            keep = adv != 0
            obs, chain, old_logp, adv = obs[keep], chain[keep], old_logp[keep], adv[keep]
        S = chain.shape[1] - 1
        return (obs, adv, chain, old_logp), len(obs) * S, {}

    def item_loss(self, data, p):
        obs, adv, chain, old_logp = data
        S = chain.shape[1] - 1
        e, j = p // S, p % S
        return self.loss(obs[e], chain[e, j], chain[e, j + 1], j, old_logp[e, j], adv[e], chain[e, -1].clamp(-1, 1))
