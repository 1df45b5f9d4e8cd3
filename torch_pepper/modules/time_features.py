"""Time-dependent Gaussian basis features (thesis Fig. 4.2)."""

from __future__ import annotations

import math

import torch
from torch import nn


class GaussianTimeFeatures(nn.Module):
    """``p`` Gaussian bumps over the step index, normalised to sum to one at every step.

    ``phi_j(t) = exp(-(t - c_j)^2 / (2 variance)) / sum_k exp(-(t - c_k)^2 / (2 variance))``
    with centres ``c_j = first + spacing * j``. The arm of Sec. 4.1 uses 19 features with
    centres 1, 4, ..., 55 and variance 3 over the steps t = 1..50.

    Args:
        num_features: ``p``.
        variance: variance of each Gaussian, in steps^2.
        spacing: distance between neighbouring centres, in steps.
        first: the first centre.

    ``forward(t)``: ``t`` of any shape ``(*S,)`` (integer or float step indices, 1-based)
    -> features ``(*S, p)`` in the default float dtype (or ``t``'s dtype if floating).

    >>> f = GaussianTimeFeatures(19, variance=3.0, spacing=3.0)
    >>> phi = f(torch.arange(1, 51))
    >>> phi.shape
    torch.Size([50, 19])
    >>> bool(torch.allclose(phi.sum(-1), torch.ones(50)))
    True
    """

    centres: torch.Tensor

    def __init__(
        self, num_features: int, *, variance: float = 3.0, spacing: float = 3.0, first: float = 1.0
    ) -> None:
        super().__init__()
        if num_features < 1:
            raise ValueError(f"num_features must be >= 1, got {num_features}")
        if not (variance > 0 and math.isfinite(variance)):
            raise ValueError(f"variance must be a positive number (steps^2), got {variance}")
        self.num_features = int(num_features)
        self.variance = float(variance)
        self.register_buffer(
            "centres", first + spacing * torch.arange(num_features, dtype=torch.get_default_dtype())
        )

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        t = torch.as_tensor(t, device=self.centres.device)
        dtype = t.dtype if t.is_floating_point() else self.centres.dtype
        centres = self.centres.to(dtype)
        # log-domain softmax: the same normalisation, no underflow far from every centre
        logits = -((t.to(dtype).unsqueeze(-1) - centres) ** 2) / (2.0 * self.variance)  # (*S, p)
        return torch.softmax(logits, dim=-1)

    def extra_repr(self) -> str:
        return f"num_features={self.num_features}, variance={self.variance}"
