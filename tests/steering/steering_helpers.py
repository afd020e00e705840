"""Modules the steering tests share."""
from torch import nn


class LastHead(nn.Module):
    """A chunk critic read at its full-chunk head: ``(obs, noise) -> [*B, atoms]`` (a tiny noise critic)."""

    def __init__(self, critic):
        super().__init__()
        self.critic = critic

    def forward(self, obs, noise):
        return self.critic(obs, noise)[..., -1, :]
