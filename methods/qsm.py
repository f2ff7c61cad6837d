"""QSM, Q-score matching (Psenka et al. 2024), as DPPO's port fine-tunes a pretrained chunked diffusion
policy (`model/diffusion/diffusion_qsm.py`, `agent/finetune/train_qsm_diffusion_agent.py`): the denoiser's
noise prediction is regressed onto the action-gradient of a learned Q,

    a~ = sqrt(ab_t) a + sqrt(1 - ab_t) eps,   t ~ U{0..K-1}, a a replayed chunk
    loss = || -eps_theta(a~, t, s) - M_q mean_i grad_a~ Q_i(s, a~) ||^2        (the score pushed up Q)

with the gradient taken at the noised replay action, as the released code does (the paper's algorithm
block takes it at the denoised action). Double-Q critics over (s, executed chunk) learn by 1-step TD
with target min_i Qbar_i(s', a'), a' a stochastic DDPM sample (no entropy term); truncations bootstrap.
Rollouts sample DDPM over all K steps with the std floored at 0.1; evaluation is the harness's DDPM.

The template (bench.offpolicy) holds the buffer and the schedule; a DPPO iteration (n_envs x n_steps
chunk steps, then replay_ratio passes of batch_size over the new data) is n_envs x n_steps x utd updates
with utd = replay_ratio / batch_size.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from bench import OffPolicyMethod, QEnsemble, SamplerConfig, descend, polyak, register_method, td_target


@dataclass(frozen=True)
class QSMConfig:
    # cfg/gym/finetune/hopper-v2/ft_qsm_diffusion_mlp.yaml; the manipulation preset takes the robomimic
    # state configs' (can, lift)
    n_envs: int = 40
    n_steps: int = 500  # chunk steps per env per iteration
    batch_size: int = 1_000
    utd: float = 0.016  # replay_ratio 16 / batch 1,000: 320 updates per 20,000 transitions
    buffer_size: int = 1_000_000  # 25,000 vector steps x 40 envs
    learning_starts: int = 0  # updates from the first iteration (critic only at first, below)
    critic_warmup_iters: int = 5  # iterations whose updates train only the critic
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    gamma: float = 0.99  # per chunk step
    tau: float = 0.005
    q_grad_coeff: float = 10.0  # M_q (the official QSM's config: 50)
    reward_scale: float = 0.01  # scale_reward_factor
    n_critics: int = 2
    critic_dims: tuple[int, ...] = (256, 256, 256)  # CriticObsAct: its residual_style is misspelt, so a plain MLP
    critic_activation: str = "mish"
    min_sampling_std: float = 0.1  # min_sampling_denoising_std of the rollouts' DDPM


@register_method("qsm")
class QSM(OffPolicyMethod):
    Config = QSMConfig
    policy_family = "diffusion"
    eval_sampler = "ddpm"
    # an iteration as DPPO's and the other iteration-based methods': the budget's rollout size
    rollout_fields = ("n_envs", "n_steps")
    transient = (*OffPolicyMethod.transient, "sampler")
    presets = {
        "manipulation": {"n_envs": 50, "n_steps": 300, "buffer_size": 250_000, "actor_lr": 1e-5, "gamma": 0.999,
                         "reward_scale": 1.0},
        "toy": {"reward_scale": 1.0, "utd": 0.05},
    }
    config_ranges = {"utd": (1e-4, 100.0), "q_grad_coeff": (0.0, 1e4)}

    def __init__(self, cfg: QSMConfig, ctx):
        super().__init__(cfg, ctx)
        self.actor = ctx.policy
        H, Da = self.actor.shape
        self.n_exec = ctx.policy_spec.act_steps * Da
        self.critic = QEnsemble(ctx.policy_spec.obs_dim, self.n_exec, cfg.n_critics, cfg.critic_dims,
                                cfg.critic_activation)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.AdamW(self.actor.net.parameters(), lr=cfg.actor_lr, weight_decay=0.0)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=cfg.critic_lr, weight_decay=0.0)
        self.sampler = SamplerConfig("ddpm", min_sampling_std=cfg.min_sampling_std)
        self.iteration = 0
        self.start_replay((H, Da))  # the whole chunk: the actor's loss noises all of it

    def draw(self, obs: torch.Tensor) -> torch.Tensor:
        """A stochastic DDPM chunk (B, H, Da): the rollouts' and the target's sampler."""
        return self.actor.sample(obs, self.sampler, train=True, generator=self.ctx.generator,
                                 record_logprob=False).actions

    def explore_step(self, obs):
        chunk = self.draw(obs)
        return chunk, chunk

    def executed(self, chunk: torch.Tensor) -> torch.Tensor:
        return chunk[:, : self.ctx.policy_spec.act_steps].flatten(1)

    def train_iteration(self):
        self.iteration += 1
        return super().train_iteration()

    def update(self, b):
        cfg = self.cfg
        with torch.no_grad():
            next_q = self.critic_target(b.next_obs, self.executed(self.draw(b.next_obs))).min(0).values
            y = td_target(b.reward, b.terminated, cfg.gamma, next_q)
        q = self.critic(b.obs, self.executed(b.act))
        critic_loss = ((q - y) ** 2).mean(-1).sum()  # MSE(Q_1, y) + MSE(Q_2, y)
        stats = {"critic_loss": descend(critic_loss, self.critic_opt), "q": q.mean().item(), "actor_loss": 0.0}
        if self.iteration > cfg.critic_warmup_iters:
            stats["actor_loss"] = self.actor_step(b)
        polyak(self.critic_target, self.critic, cfg.tau)
        return stats

    def actor_step(self, b) -> float:
        """One step of the score-matching loss on the replayed chunks."""
        a, B = b.act, len(b.act)
        t = torch.randint(0, self.actor.K, (B,), generator=self.ctx.generator)
        eps = torch.randn(a.shape, generator=self.ctx.generator)
        ab = self.actor.alphas_cumprod[t].view(-1, 1, 1)
        a_noised = (ab.sqrt() * a + (1 - ab).sqrt() * eps).requires_grad_(True)
        q = self.critic(b.obs, self.executed(a_noised)).sum(0) / self.cfg.n_critics  # mean over the critics
        (grad,) = torch.autograd.grad(q.sum(), a_noised)  # zero on chunk steps the critic does not read
        loss = ((-self.actor.eps(a_noised.detach(), t, b.obs) - self.cfg.q_grad_coeff * grad) ** 2).mean()
        return descend(loss, self.actor_opt)
