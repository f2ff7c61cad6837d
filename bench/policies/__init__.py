"""Shared policy code: networks, the diffusion policy with its samplers, the Gaussian policy."""
