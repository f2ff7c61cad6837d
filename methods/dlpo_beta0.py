"""DLPO with beta (`demo_coef`) = 0: the same group policy gradient with no denoising (demonstration) term, i.e. DDPO
over episodes. The ablation behind DLPO's claim that dropping the term degrades fine-tuning; every other
setting is DLPO's (methods/dlpo.py), so the two rows of a leaderboard differ in beta only."""

from __future__ import annotations

from dataclasses import dataclass

from bench import register_method
from methods.dlpo import DLPO, DLPOConfig


@dataclass(frozen=True)
class DLPOBeta0Config(DLPOConfig):
    demo_coef: float = 0.0


@register_method("dlpo_beta0")
class DLPOBeta0(DLPO):
    Config = DLPOBeta0Config
