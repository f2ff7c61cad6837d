"""DSRL-NA (Wagenmaker et al. 2025, "Steering Your Diffusion Policy with Latent Space RL"): the
pretrained diffusion policy stays frozen and a noise policy pi^W(s) chooses the initial noise w that its
deterministic DDIM sampler (eta = 0, the DPPO "leading" grid) denoises into the executed chunk. Noise
aliasing: the critic Q^A(s, a) learns in action space from replayed chunks, a noise critic Q^W(s, w) is
distilled from it (Q^W(s, w) ~ Q^A(s, DDIM(s, w)), w ~ N(0, I)), and pi^W maximizes Q^W with SAC's
entropy term (target entropy 0).

One update (every value from the released code's defaults, docs/reference/methods.md):
    w, log pi  <- pi^W(s);   alpha step on -log alpha (log pi + H)
    y = r + gamma (1 - terminated) (min_i Qbar^A_i(s', DDIM(s', w')) - alpha log pi(w'|s')),  w' ~ pi^W(s')
    Q^A step on 0.5 sum_i MSE(Q^A_i(s, a), y);   pi^W step on alpha log pi - min_i Q^W_i(s, w)
    Qbar^A <- Polyak(Q^A, tau)
and after each round of updates, `noise_critic_steps` distillation steps on fresh states and fresh
unclipped noise, head by head. The template (bench.offpolicy) holds the buffer, warm-up and schedule.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from bench import (
    EvalParts,
    NoiseSteer,
    OffPolicyMethod,
    QEnsemble,
    SamplerConfig,
    SquashedGaussian,
    Temperature,
    combine_q,
    descend,
    ensemble_mse,
    polyak,
    register_method,
    td_target,
)


@dataclass(frozen=True)
class DSRLConfig:
    # defaults: cfg/gym/dsrl_hopper.yaml, but for the update schedule (docs/reference/methods.md): a round
    # of 20 updates and 10 distillation steps (the reference's train call) every 10 chunk steps of the 4
    # envs, not every 2 (gym) or every 1 (robomimic): utd 0.5 instead of 2.5 / 5.0, which on 2 CPU cores
    # would take 4-8 hours per quick trial. The reference: --set dsrl.n_steps=2 --set dsrl.utd=2.5
    n_envs: int = 4
    n_steps: int = 10  # chunk steps per env between update rounds (train_freq; the reference's 2)
    utd: float = 0.5  # gradient updates per transition (the reference's 2.5: 20 per 2 x 4 transitions)
    noise_critic_steps: int = 10  # Q^W distillation steps after each round
    batch_size: int = 256
    buffer_size: int = 10_000_000  # transitions
    learning_starts: int = 8_004  # warm-up transitions of the base policy (2,001 vector steps x 4 envs)
    lr: float = 3e-4  # actor, both critics, temperature
    gamma: float = 0.99  # per chunk step
    tau: float = 0.005
    n_critics: int = 2
    combine: str = "min"  # ensemble backup: min (the reference) or mean
    net_dims: tuple[int, ...] = (128, 128, 128)  # actor, Q^A and Q^W
    activation: str = "tanh"
    layer_norm: bool = True
    alpha_init: float = 1.0
    target_entropy: float = 0.0
    noise_bound: float = 1.0  # the noise actor's box: the released code bounds DSRL-NA by the action box
    ddim_steps: int = 5  # DDIM steps of the frozen base policy (gym 5, robomimic 8)
    reward_scale: float = 1.0


@register_method("dsrl")
class DSRL(OffPolicyMethod):
    Config = DSRLConfig
    policy_family = "diffusion"
    eval_sampler = "ode"  # the base policy's DDIM (eta = 0) from the steered noise
    transient = (*OffPolicyMethod.transient, "base_sampler", "steer", "shape")
    presets = {
        # dsrl_can.yaml: 6,004 warm-up transitions, 8 DDIM steps; its schedule (train_freq 1, utd 20 per 4
        # transitions: n_steps=1, utd=5) and 3 x 2048 networks are one --set away, see the docs for their cost
        "manipulation": {"learning_starts": 6_004, "ddim_steps": 8, "net_dims": (256, 256, 256)},
        # toy bandit episodes are one env step: a quick budget is 40,000 transitions
        "toy": {"learning_starts": 64, "utd": 0.1, "noise_critic_steps": 2, "net_dims": (64, 64)},
    }
    config_ranges = {"noise_bound": (0.1, 10.0), "utd": (1e-3, 100.0), "ddim_steps": (1, 1000)}
    config_choices = {"combine": ("min", "mean")}

    def __init__(self, cfg: DSRLConfig, ctx):
        super().__init__(cfg, ctx)
        self.base = ctx.policy.requires_grad_(False)  # frozen: DSRL trains no weight of the pretrained policy
        self.shape = tuple(self.base.shape)  # the noise has the chunk's shape (H, Da)
        obs_dim, n_noise = ctx.policy_spec.obs_dim, self.shape[0] * self.shape[1]
        self.n_exec = ctx.policy_spec.act_steps * self.shape[1]
        net = (cfg.net_dims, cfg.activation, cfg.layer_norm)
        self.actor = SquashedGaussian(obs_dim, n_noise, *net)
        self.build_critics(obs_dim, n_noise)
        self.temperature = Temperature(cfg.alpha_init)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.alpha_opt = torch.optim.Adam(self.temperature.parameters(), lr=cfg.lr)
        self.base_sampler = SamplerConfig("ode", steps=cfg.ddim_steps, spacing="leading")
        self.steer = NoiseSteer(self.actor, cfg.noise_bound, self.shape)
        self.start_replay(self.stored_shape())

    def build_critics(self, obs_dim: int, n_noise: int) -> None:
        """The TD critic (here Q^A over the executed chunk) with its Polyak target, and Q^W(s, w / bound)
        without one."""
        cfg, net = self.cfg, (self.cfg.net_dims, self.cfg.activation, self.cfg.layer_norm)
        self.critic = QEnsemble(obs_dim, self.n_exec, cfg.n_critics, *net)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.q_noise = QEnsemble(obs_dim, n_noise, cfg.n_critics, *net)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self.q_noise_opt = torch.optim.Adam(self.q_noise.parameters(), lr=cfg.lr)

    # -- the frozen base policy, steered ------------------------------------------------------------
    @torch.no_grad()
    def denoise(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """obs (B, obs_dim), noise (B, H, Da) -> the base policy's deterministic chunk (B, H, Da)."""
        return self.base.sample(obs, self.base_sampler, train=False, generator=self.ctx.generator,
                                init_noise=noise).actions

    def draw_noise(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (w (B, H, Da) in [-bound, bound], log pi^W(w|s) (B,)), reparameterized."""
        a, logp = self.actor.sample(obs, self.ctx.generator)
        return self.cfg.noise_bound * a.view(-1, *self.shape), logp

    def eval_parts(self):
        return EvalParts(self.base_sampler, steer=self.steer)

    def eval_sampler_config(self):
        return self.base_sampler

    def policy_nfe(self):
        return self.base.nfe

    # -- what the buffer holds, how the env is stepped ------------------------------------------------
    def stored_shape(self) -> tuple[int, ...]:
        return (self.ctx.policy_spec.act_steps, self.shape[1])  # the executed chunk (noise aliasing)

    def store(self, chunk: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return chunk[:, : self.ctx.policy_spec.act_steps]

    def explore_step(self, obs):
        w, _ = self.draw_noise(obs)
        chunk = self.denoise(obs, w)
        return chunk, self.store(chunk, w)

    def warmup_step(self, obs):
        """The base policy itself: w ~ N(0, I), unclipped (the reference's warm-up)."""
        w = torch.randn(obs.shape[0], *self.shape, generator=self.ctx.generator)
        chunk = self.denoise(obs, w)
        return chunk, self.store(chunk, w)

    # -- updates -----------------------------------------------------------------------------------------
    def executed(self, chunk: torch.Tensor) -> torch.Tensor:
        return chunk[:, : self.ctx.policy_spec.act_steps].flatten(1)

    def alpha_step(self, logp: torch.Tensor) -> tuple[torch.Tensor, float]:
        """-> (this update's alpha, read before its step as SB3 does; the temperature's loss)."""
        alpha = self.temperature.alpha
        loss = self.temperature.loss(logp, self.cfg.target_entropy)
        return alpha, descend(loss, self.alpha_opt)

    def next_q(self, next_obs: torch.Tensor, w_next: torch.Tensor) -> torch.Tensor:
        """The target critic at (s', w') -> (n, B): DSRL-NA reads it at the denoised chunk DDIM(s', w')."""
        return self.critic_target(next_obs, self.executed(self.denoise(next_obs, w_next)))

    def noise_critic(self) -> QEnsemble:
        """The critic the noise actor maximizes: Q^W (DSRL-NA's distilled one)."""
        return self.q_noise

    def update(self, b):
        cfg = self.cfg
        w_pi, logp = self.draw_noise(b.obs)
        alpha, alpha_loss = self.alpha_step(logp)
        with torch.no_grad():
            w_next, logp_next = self.draw_noise(b.next_obs)
            next_v = combine_q(self.next_q(b.next_obs, w_next), cfg.combine) - alpha * logp_next
            y = td_target(b.reward, b.terminated, cfg.gamma, next_v)
        q = self.critic(b.obs, b.act)
        critic_loss = ensemble_mse(q, y)
        descend(critic_loss, self.critic_opt)
        # noise critics see w / bound, in [-1, 1] (SB3's scale_action)
        q_pi = self.noise_critic()(b.obs, w_pi / cfg.noise_bound)
        actor_loss = (alpha * logp - combine_q(q_pi, cfg.combine)).mean()
        descend(actor_loss, self.actor_opt)
        polyak(self.critic_target, self.critic, cfg.tau)
        return {"critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(), "alpha": alpha.item(),
                "alpha_loss": alpha_loss, "entropy": -logp.mean().item(), "q": q.mean().item()}

    def after_updates(self, n):
        """Distil Q^W from Q^A: head i of Q^W(s, w) regresses on head i of Q^A(s, DDIM(s, w)), w ~ N(0, I)."""
        losses = []
        for _ in range(self.cfg.noise_critic_steps):
            obs = self.replay.states(self.cfg.batch_size, self.ctx.generator)
            w = torch.randn(obs.shape[0], *self.shape, generator=self.ctx.generator)
            with torch.no_grad():
                target = self.critic(obs, self.executed(self.denoise(obs, w)))
            loss = ensemble_mse(self.q_noise(obs, w / self.cfg.noise_bound), target)
            losses.append(descend(loss, self.q_noise_opt))
        return {"noise_critic_loss": sum(losses) / len(losses)} if losses else {}
