"""Building blocks shared by GeomPrompt and GeomPrompt-Recovery.

Reimplements the prompt-module parts of "GeomPrompt" (paper, sections 3.2-3.3) as released
in the authors' repository kja7/geomprompt (MIT licence): the CNN decoder, the fixed anti-aliased
upsampler, the PromptAdapter, the hard low-pass projection and the Recovery depth-condition
encoder. Module and attribute names follow the official state dict so that released checkpoints
load with a strict ``load_state_dict`` (layer by layer: docs/prompt_modules.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "DepthConditionEncoder",
    "GaussianBlur",
    "ProgressiveUpsampler",
    "PromptAdapter",
    "PromptDecoder",
    "gaussian_kernel",
    "low_pass_projection",
]


class PromptDecoder(nn.Module):
    """Token grid to low-resolution residual: ``(B,C,H/16,W/16) -> (B,1,H/8,W/8)``.

    Bilinear x2 (``align_corners=False``), then two conv3x3 + BN + ReLU blocks and a conv1x1
    projection (``conv1``, ``bn1``, ``conv2``, ``bn2``, ``conv3``).

    Args:
        in_channels: channels of the token grid (384 for ViT-S).
        hidden_channels: width of the two 3x3 blocks.
        out_channels: channels of the residual (1).
    """

    def __init__(self, in_channels: int = 384, hidden_channels: int = 256, out_channels: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden_channels, kernel_size=3, padding=1)
        self.bn1 = nn.BatchNorm2d(hidden_channels)
        self.conv2 = nn.Conv2d(hidden_channels, hidden_channels, kernel_size=3, padding=1)
        self.bn2 = nn.BatchNorm2d(hidden_channels)
        self.conv3 = nn.Conv2d(hidden_channels, out_channels, kernel_size=1)

    def forward(self, x: Tensor) -> Tensor:
        """``(B,C,h,w) -> (B,out_channels,2h,2w)``."""
        x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        return self.conv3(x)


def gaussian_kernel(size: int = 5, sigma: float = 1.0) -> Tensor:
    """A separable Gaussian ``(size, size)``, normalised to sum 1, float32."""
    coords = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
    g = torch.exp(-(coords**2) / (2 * sigma**2))
    g = g / g.sum()
    return torch.outer(g, g)


class GaussianBlur(nn.Module):
    """Fixed depthwise Gaussian blur with zero padding; the kernel is the buffer ``weight``.

    Args:
        channels: number of channels blurred independently.
        kernel_size: odd kernel size (5).
        sigma: Gaussian standard deviation in pixels (1.0).
    """

    weight: Tensor

    def __init__(self, channels: int = 1, kernel_size: int = 5, sigma: float = 1.0):
        super().__init__()
        self.channels = channels
        self.padding = kernel_size // 2
        kernel = gaussian_kernel(kernel_size, sigma).view(1, 1, kernel_size, kernel_size)
        self.register_buffer("weight", kernel.repeat(channels, 1, 1, 1))

    def forward(self, x: Tensor) -> Tensor:
        """``(B,C,H,W) -> (B,C,H,W)``."""
        return F.conv2d(x, self.weight, padding=self.padding, groups=self.channels)


class ProgressiveUpsampler(nn.Module):
    """Fixed anti-aliased x8 upsampler: ``(B,C,h,w) -> (B,C,8h,8w)``.

    Three times: bilinear x2 (``align_corners=False``) then a fixed 5x5 Gaussian (sigma 1, zero
    padding 2). No learnable parameters; the kernels are buffers ``blur1..3.weight``.
    """

    def __init__(self, channels: int = 1, kernel_size: int = 5, sigma: float = 1.0):
        super().__init__()
        self.blur1 = GaussianBlur(channels, kernel_size, sigma)
        self.blur2 = GaussianBlur(channels, kernel_size, sigma)
        self.blur3 = GaussianBlur(channels, kernel_size, sigma)

    def forward(self, x: Tensor) -> Tensor:
        """``(B,C,h,w) -> (B,C,8h,8w)``."""
        for blur in (self.blur1, self.blur2, self.blur3):
            x = F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)
            x = blur(x)
        return x


class PromptAdapter(nn.Module):
    """Residual refinement in normalised prompt space: ``(B,3,H,W) -> (B,3,H,W)``.

    ``x + conv3(relu(conv2(relu(conv1(x)))))`` with conv1 1x1 ``3->16``, conv2 3x3 ``16->16``
    (padding 1) and conv3 1x1 ``16->3``. ``conv3`` starts at zero, so the adapter starts as the
    identity. The convolutions run in channels-last layout (several times faster on CPU for
    these few channels, same values); the output keeps the default layout.
    """

    def __init__(self, channels: int = 3, hidden: int = 16):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, hidden, kernel_size=1)
        self.conv2 = nn.Conv2d(hidden, hidden, kernel_size=3, padding=1)
        self.conv3 = nn.Conv2d(hidden, channels, kernel_size=1)
        nn.init.zeros_(self.conv3.weight)
        nn.init.zeros_(self.conv3.bias)

    def forward(self, x: Tensor) -> Tensor:
        """``(B,3,H,W) -> (B,3,H,W)``."""
        r = F.relu(self.conv1(x.contiguous(memory_format=torch.channels_last)))
        r = F.relu(self.conv2(r))
        return (x + self.conv3(r)).contiguous()


def low_pass_projection(x: Tensor, factor: int = 2) -> Tensor:
    """Hard low-pass: average-pool by ``factor`` then bilinear back, ``(B,C,H,W) -> (B,C,H,W)``.

    ``factor=1`` is the identity (the "no low-pass" ablation).
    """
    if factor == 1:
        return x
    h, w = x.shape[-2:]
    down = F.avg_pool2d(x, factor)
    return F.interpolate(down, size=(h, w), mode="bilinear", align_corners=False)


class DepthConditionEncoder(nn.Module):
    """Recovery's depth branch: ``(B,3,H,W) -> (B,64,H/16,W/16)``.

    Four conv3x3 stride 2 padding 1, each followed by ReLU, ``3->32->64->64->64`` (``net.0``,
    ``net.2``, ``net.4``, ``net.6``).

    The convolutions start with He (Kaiming) normal weights for ReLU and zero biases, so the
    features start at about the scale of the normalised depth, as the ViT's tokens beside them
    in the fuser do (unit scale). With PyTorch's default initialisation each layer shrinks
    them, to about 1/50 of the tokens' scale after four: the fuser would start on the RGB alone
    and Recovery learn its first corrections without seeing the depth (docs/prompt_modules.md).
    """

    def __init__(self, in_channels: int = 3, hidden: int = 32, out_channels: int = 64):
        super().__init__()
        widths = [in_channels, hidden, 2 * hidden, out_channels, out_channels]
        layers: list[nn.Module] = []
        for cin, cout in zip(widths[:-1], widths[1:]):
            conv = nn.Conv2d(cin, cout, kernel_size=3, stride=2, padding=1)
            nn.init.kaiming_normal_(conv.weight, nonlinearity="relu")
            nn.init.zeros_(conv.bias)
            layers += [conv, nn.ReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        """``(B,3,H,W) -> (B,64,ceil(H/16),ceil(W/16))``."""
        return self.net(x)
