"""The networks of the off-policy family (bench.offpolicy): Q ensembles, tanh-squashed Gaussian actors,
the learned temperature, and Polyak averaging.

Shapes: obs (B, obs_dim) normalized; actions are flattened (B, A) inside the networks, where A is the
executed chunk's Ta x Da (or a noise chunk's H x Da for DSRL).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from bench.policies.nets import ACTIVATIONS, LOG_2PI, run_on_device


def dense(in_dim: int, dims: tuple[int, ...], out_dim: int, activation: str = "relu",
          layer_norm: bool = False) -> nn.Sequential:
    """Linear [-> LayerNorm] -> activation per hidden layer, then a Linear output: SB3's create_mlp,
    with DSRL's LayerNorm after each hidden Linear when `layer_norm`."""
    layers: list[nn.Module] = []
    prev = in_dim
    for d in dims:
        layers += [nn.Linear(prev, d), *([nn.LayerNorm(d)] if layer_norm else []), ACTIVATIONS[activation]()]
        prev = d
    layers.append(nn.Linear(prev, out_dim))
    return nn.Sequential(*layers)


class QEnsemble(nn.Module):
    """n independent critics Q_i(s, a): (B, obs_dim), (B, A) -> (n, B)."""

    def __init__(self, obs_dim: int, act_dim: int, n: int = 2, dims: tuple[int, ...] = (256, 256),
                 activation: str = "relu", layer_norm: bool = False):
        super().__init__()
        self.heads = nn.ModuleList(dense(obs_dim + act_dim, dims, 1, activation, layer_norm) for _ in range(n))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, act.flatten(1)], -1)
        return torch.stack([run_on_device(h, x).squeeze(-1) for h in self.heads])


def combine_q(q: torch.Tensor, how: str = "min") -> torch.Tensor:
    """(n, B) -> (B,): the clipped double-Q minimum (SB3, DSRL) or the mean over the ensemble."""
    return q.min(0).values if how == "min" else q.mean(0)


class SquashedGaussian(nn.Module):
    """SB3's SAC actor: a = tanh(u), u ~ N(mu(s), sigma(s)^2), mu and log sigma linear heads on one
    trunk, log sigma clamped to [-20, 2]; -> actions in [-1, 1]^A. A caller scales them to its box
    (DSRL's noise bound)."""

    LOG_STD_RANGE = (-20.0, 2.0)

    def __init__(self, obs_dim: int, act_dim: int, dims: tuple[int, ...] = (256, 256), activation: str = "relu",
                 layer_norm: bool = False):
        super().__init__()
        self.spec = {"obs_dim": obs_dim, "act_dim": act_dim, "dims": list(dims), "activation": activation,
                     "layer_norm": layer_norm}  # plain data: an exported policy rebuilds the actor from it
        trunk = dense(obs_dim, dims, act_dim, activation, layer_norm)
        self.trunk, self.mu = trunk[:-1], trunk[-1]
        self.log_std = nn.Linear(dims[-1] if dims else obs_dim, act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (mu (B, A), log sigma (B, A)) before the squash."""
        h = run_on_device(self.trunk, obs)
        return run_on_device(self.mu, h), run_on_device(self.log_std, h).clamp(*self.LOG_STD_RANGE)

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized draw -> (a (B, A) in [-1, 1], log pi(a|s) (B,)), differentiable in the weights."""
        mu, log_std = self(obs)
        return squashed_sample(mu, log_std, generator)

    def mode(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic action tanh(mu(s)) (B, A): what evaluation acts with."""
        return torch.tanh(self(obs)[0])


def squashed_sample(mu: torch.Tensor, log_std: torch.Tensor, generator: torch.Generator | None = None):
    """a = tanh(mu + sigma z), z ~ N(0, I); log pi = sum_i [log N(u_i; mu_i, sigma_i) - log(1 - a_i^2 + 1e-6)]
    (SB3's TanhBijector correction, its epsilon). mu, log_std (B, A) -> (a (B, A), log pi (B,))."""
    z = torch.randn(mu.shape, generator=generator)
    u = mu + log_std.exp() * z
    a = torch.tanh(u)
    logp = (-0.5 * z**2 - log_std - 0.5 * LOG_2PI).sum(-1) - torch.log(1 - a**2 + 1e-6).sum(-1)
    return a, logp


class NoiseSteer(nn.Module):
    """DSRL's steering at evaluation: obs (B, obs_dim) -> the initial noise (B, H, Da) = bound * tanh(mu(s))
    that the frozen base sampler denoises (deterministically). `spec` rebuilds it (`from_spec`)."""

    def __init__(self, actor: SquashedGaussian, bound: float, shape: tuple[int, int]):
        super().__init__()
        self.actor, self.bound, self.shape = actor, float(bound), tuple(shape)

    @property
    def spec(self) -> dict:
        return {"actor": self.actor.spec, "bound": self.bound, "shape": list(self.shape)}

    @classmethod
    def from_spec(cls, spec: dict) -> NoiseSteer:
        return cls(SquashedGaussian(**{**spec["actor"], "dims": tuple(spec["actor"]["dims"])}), spec["bound"],
                   tuple(spec["shape"]))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (self.bound * self.actor.mode(obs)).view(-1, *self.shape)


class Temperature(nn.Module):
    """SAC's learned entropy coefficient alpha = exp(log_alpha) (SB3's ent_coef="auto_<init>")."""

    def __init__(self, init: float = 1.0):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.tensor(math.log(init)))

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp().detach()

    def loss(self, logp: torch.Tensor, target_entropy: float) -> torch.Tensor:
        """SB3's -(log alpha (log pi + target entropy)).mean(), log pi detached."""
        return -(self.log_alpha * (logp.detach() + target_entropy)).mean()


@torch.no_grad()
def polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) target + tau source, parameter by parameter (SB3's polyak_update)."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.mul_(1 - tau).add_(s, alpha=tau)
