"""Small networks that map an IMU window (and the initial state) to spline-knot tangents.

All take ``imu`` (B, S, C) and ``state`` (B, E), both already normalized, and return (B, N, D)
knot tangents for :class:`torchspline.SplineLayer`. The output layer starts at zero, so an
untrained network predicts identity knots (no motion), the baseline the loss is compared with.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

ARCHITECTURES = ("mlp", "conv", "gru")


class _KnotHead(nn.Module):
    """features (B, F) + state (B, E) → knot tangents (B, N, D) through one hidden layer."""

    def __init__(self, features: int, state_dim: int, num_knots: int, tangent_dim: int, hidden: int) -> None:
        super().__init__()
        self.shape = (num_knots, tangent_dim)
        self.hidden = nn.Sequential(nn.Linear(features + state_dim, hidden), nn.GELU())
        self.out = nn.Linear(hidden, num_knots * tangent_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, features: Tensor, state: Tensor) -> Tensor:
        return self.out(self.hidden(torch.cat([features, state], -1))).unflatten(-1, self.shape)


class MLPEncoder(nn.Module):
    """The flattened window through two hidden layers."""

    def __init__(self, samples: int, channels: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Flatten(), nn.Linear(samples * channels, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU()
        )
        self.features = hidden

    def forward(self, imu: Tensor) -> Tensor:
        return self.net(imu)


class ConvEncoder(nn.Module):
    """Three strided 1-D convolutions over time, then average pooling to 8 time cells (about one per knot)."""

    def __init__(self, samples: int, channels: int, hidden: int) -> None:
        super().__init__()
        width, cells = max(hidden // 4, 8), 8
        self.net = nn.Sequential(
            nn.Conv1d(channels, width, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv1d(width, width, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv1d(width, width, 5, stride=2, padding=2),
            nn.GELU(),
            nn.AdaptiveAvgPool1d(cells),
            nn.Flatten(),
        )
        self.features = cells * width

    def forward(self, imu: Tensor) -> Tensor:
        return self.net(imu.transpose(1, 2))  # (B, C, S) for Conv1d


class GRUEncoder(nn.Module):
    """A one-layer GRU over the samples; its last hidden state."""

    def __init__(self, samples: int, channels: int, hidden: int) -> None:
        super().__init__()
        self.gru = nn.GRU(channels, hidden, batch_first=True)
        self.features = hidden

    def forward(self, imu: Tensor) -> Tensor:
        return self.gru(imu)[1][-1]


ENCODERS = {"mlp": MLPEncoder, "conv": ConvEncoder, "gru": GRUEncoder}


class KnotPredictor(nn.Module):
    """IMU window → knot tangents: an encoder (``mlp``, ``conv`` or ``gru``) and a knot head.

    Args:
        architecture: one of :data:`ARCHITECTURES`.
        samples, channels: the window's S and C. state_dim: E.
        num_knots, tangent_dim: N and D of the output. hidden: width of the hidden layers.
    """

    def __init__(
        self, architecture: str, samples: int, channels: int, state_dim: int, num_knots: int, tangent_dim: int, hidden: int = 128
    ) -> None:
        super().__init__()
        if architecture not in ENCODERS:
            raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
        self.encoder = ENCODERS[architecture](samples, channels, hidden)
        self.head = _KnotHead(self.encoder.features, state_dim, num_knots, tangent_dim, hidden)

    def forward(self, imu: Tensor, state: Tensor) -> Tensor:
        """imu (B, S, C), state (B, E) → (B, N, D)."""
        return self.head(self.encoder(imu), state)
