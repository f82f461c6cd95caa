"""PilotNet as NVIDIA specified it (Bojarski et al., 2016), in PyTorch.

Input: the YUV planes of a 66x200 frame, values 0..255, as made by
`rolle.pipeline.preprocess`. Normalisation is a fixed layer inside the model, so
the car feeds the same bytes it trained on. Five convolutions, then fully
connected 100, 50, 10, 1: 252,219 parameters. `PilotNet(outputs=2)` ends in 2 instead
(steering, throttle: 252,230 parameters), the model that chooses its speed.

Training fits the raw output (an unbounded regression keeps gradients alive at
full lock); in eval mode, and so in the exported ONNX, every output is clamped to
[-1, 1]. The clamp adds no parameters.

The exported graph computes the same function in a form onnxruntime runs faster
(`for_export`): the ELU after each of the two widest layers is written with
elementwise Min, Exp, Sub and Max, which it vectorises, instead of its Elu kernel.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

PARAMETERS = 252_219
# The ELUs after the first two convolutions (24 x 31 x 98 and 36 x 14 x 47 values): there
# onnxruntime's Elu kernel costs about a quarter of an inference. After the smaller layers
# one kernel is cheaper than four, so they keep it.
WIDE_ELUS = (1, 3)  # indices in PilotNet.features


class PilotNet(nn.Module):
    def __init__(self, outputs: int = 1) -> None:
        super().__init__()
        if outputs not in (1, 2):
            raise ValueError(
                f"PilotNet predicts steering (1) or steering and throttle (2), not {outputs}"
            )
        self.outputs = outputs
        self.features = nn.Sequential(
            nn.Conv2d(3, 24, 5, stride=2),
            nn.ELU(),
            nn.Conv2d(24, 36, 5, stride=2),
            nn.ELU(),
            nn.Conv2d(36, 48, 5, stride=2),
            nn.ELU(),
            nn.Conv2d(48, 64, 3),
            nn.ELU(),
            nn.Conv2d(64, 64, 3),
            nn.ELU(),
        )
        self.head = nn.Sequential(
            nn.Flatten(),  # 64 x 1 x 18 = 1152 features
            nn.Linear(1152, 100),
            nn.ELU(),
            nn.Linear(100, 50),
            nn.ELU(),
            nn.Linear(50, 10),
            nn.ELU(),
            nn.Linear(10, outputs),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.head(self.features(x / 127.5 - 1.0))
        if not self.training:
            y = y.clamp(-1.0, 1.0)
        return y


class MaxExpELU(nn.Module):
    """ELU (alpha 1) as max(x, exp(min(x, 0)) - 1): exp(x) - 1 <= x for every x, equal
    at 0, so this is ELU itself, rounding aside. Used only in the exported graph."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.maximum(x, torch.exp(torch.clamp(x, max=0.0)) - 1.0)


def for_export(model: PilotNet) -> PilotNet:
    """A copy of a trained model in eval mode, its wide ELUs as MaxExpELU: the same
    parameters under the same names (an exported file's weights read back as a state
    dict), the same outputs, a faster graph."""
    out = copy.deepcopy(model).eval()
    for i in WIDE_ELUS:
        if not isinstance(out.features[i], nn.ELU):
            raise TypeError(f"features[{i}] is {type(out.features[i]).__name__}, not ELU")
        out.features[i] = MaxExpELU()
    return out


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
