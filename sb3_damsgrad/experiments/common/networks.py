"""The paper's network, shared by the supervised experiments."""

from __future__ import annotations

from torch import nn

__all__ = ["make_network"]


def make_network(input_dim: int, hidden: int = 100, layers: int = 5, output_dim: int = 1) -> nn.Sequential:
    """The paper's network: ``layers`` hidden layers of ``hidden`` units, each Linear, LayerNorm, SiLU (Swish).

    :param input_dim: input dimension
    :param hidden: units per hidden layer
    :param layers: number of hidden layers
    :param output_dim: output dimension
    """
    modules: list[nn.Module] = []
    width = input_dim
    for _ in range(layers):
        modules += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.SiLU()]
        width = hidden
    modules.append(nn.Linear(width, output_dim))
    return nn.Sequential(*modules)
