"""The ``Skinning`` Module: a rest mesh and its weights as buffers, :func:`torchlip.functional.skin` in forward."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchlip.functional.skinning import DEFAULT_CHUNK, skin


class Skinning(nn.Module):
    """Linear blend skinning of a fixed rest mesh, ``v' = Σ_i w_i M_i v`` (the seed's eq. 12).

    Args:
        vertices: ``(V, 3)`` rest positions.
        weights: ``(V, n)`` skinning weights.
        chunk: frames per matrix product (see :func:`torchlip.functional.skin`).

    ``forward(transforms (..., n, 4, 4) | (..., n, 3, 4)) -> (..., V, 3)``.
    """

    def __init__(self, vertices: Tensor, weights: Tensor, chunk: int | None = DEFAULT_CHUNK):
        super().__init__()
        vertices = torch.as_tensor(vertices)
        weights = torch.as_tensor(weights, dtype=vertices.dtype)
        if weights.shape[0] != vertices.shape[0]:
            raise ValueError(f"Skinning: {vertices.shape[0]} vertices but {weights.shape[0]} weight rows")
        self.register_buffer("vertices", vertices)
        self.register_buffer("weights", weights)
        self.chunk = chunk

    @property
    def num_bones(self) -> int:
        return self.weights.shape[1]

    def forward(self, transforms: Tensor) -> Tensor:
        return skin(self.vertices, self.weights, transforms, chunk=self.chunk)
