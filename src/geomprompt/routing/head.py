"""A small learned health head: depth statistics -> condition and severity.

Trained on the free labels of the corruption suite ("GeomPrompt", authors' code
kja7/geomprompt, MIT; docs/corruptions.md): every training depth map is left clean, zeroed
(missing) or corrupted by one of the seven corruptions at a random severity, and the head learns
to name which from :func:`~geomprompt.routing.features.depth_features`. Two layers of 32 units,
a softmax over :data:`~geomprompt.routing.health.KINDS` and a sigmoid severity; inference is
numpy (microseconds). The weights travel inside ``router.json``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geomprompt.routing.features import FEATURE_NAMES, depth_features
from geomprompt.routing.health import KINDS

__all__ = ["HeadHealth", "labelled_features", "train_head"]


@dataclass
class HeadHealth:
    """The trained head: standardisation, two hidden layers, kind logits and severity.

    Attributes:
        mean, std: ``(F,)`` feature standardisation.
        weights: ``[(W1 (F,H), b1 (H,)), (W2 (H,H), b2), (W3 (H,K+1), b3)]``; the last column
            of the output is the severity logit.
    """

    mean: np.ndarray
    std: np.ndarray
    weights: list[tuple[np.ndarray, np.ndarray]]
    name: str = "head"

    def predict(self, features: np.ndarray) -> tuple[np.ndarray, float]:
        """``(F,)`` -> ``(probabilities (K,), severity)``."""
        x = (np.asarray(features, np.float32) - self.mean) / self.std
        for w, b in self.weights[:-1]:
            x = np.maximum(x @ w + b, 0.0)
        w, b = self.weights[-1]
        out = x @ w + b
        logits = out[: len(KINDS)]
        p = np.exp(logits - logits.max())
        severity = 1.0 / (1.0 + np.exp(-float(out[len(KINDS)])))
        return (p / p.sum()).astype(np.float32), float(severity)

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": "head",
            "features": list(FEATURE_NAMES),
            "kinds": list(KINDS),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "weights": [[w.tolist(), b.tolist()] for w, b in self.weights],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "router") -> HeadHealth:
        if list(data.get("features", [])) != list(FEATURE_NAMES) or list(
            data.get("kinds", [])
        ) != list(KINDS):
            raise ValueError(
                f"{where}: the health head was trained on other statistics or kinds than this "
                "release computes; fit the router again (geomprompt fit-router)"
            )
        weights = [
            (np.asarray(w, np.float32), np.asarray(b, np.float32)) for w, b in data["weights"]
        ]
        return cls(
            np.asarray(data["mean"], np.float32), np.asarray(data["std"], np.float32), weights
        )


def labelled_features(
    depths: Sequence[np.ndarray],
    per_map: int = 12,
    seed: int = 0,
    severity_range: tuple[float, float] = (0.05, 1.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Free labels: each clean ``(H,W)`` uint8 map ``per_map`` times as clean, missing or one
    corruption (kinds in turn, severity uniform in ``severity_range``).

    Returns:
        ``(features (N,F), kind index (N,), severity (N,))``.
    """
    from geomprompt.corruptions import corrupt

    rng = np.random.default_rng(seed)
    xs, ks, ss = [], [], []
    for i, depth in enumerate(depths):
        for j in range(per_map):
            kind = KINDS[(i * per_map + j) % len(KINDS)]
            if kind == "clean":
                d, s = depth, 0.0
            elif kind == "missing":
                # partial loss too: most of the map zero (all-zero maps never reach the head)
                keep = rng.random(depth.shape) < rng.uniform(0.0, 0.05)
                d, s = np.where(keep, depth, 0).astype(np.uint8), 1.0
            else:
                s = float(rng.uniform(*severity_range))
                d = corrupt(depth, kind, s, rng)
            xs.append(depth_features(d))
            ks.append(KINDS.index(kind))
            ss.append(s)
    return np.stack(xs), np.asarray(ks, np.int64), np.asarray(ss, np.float32)


def train_head(
    features: np.ndarray,
    kinds: np.ndarray,
    severities: np.ndarray,
    hidden: int = 32,
    steps: int = 1500,
    seed: int = 0,
) -> HeadHealth:
    """Fit the head on labelled features (full batch, AdamW, cross-entropy + severity MSE).

    Args:
        features: ``(N,F)``.
        kinds: ``(N,)`` indices into :data:`~geomprompt.routing.health.KINDS`.
        severities: ``(N,)`` in [0, 1].
        hidden: units per hidden layer.
        steps: optimizer steps.
        seed: torch seed of the initial weights.
    """
    import torch
    from torch import nn

    x = np.asarray(features, np.float32)
    mean, std = x.mean(0), x.std(0) + 1e-3
    g = torch.Generator().manual_seed(seed)
    xt = torch.from_numpy((x - mean) / std)
    kt = torch.from_numpy(np.asarray(kinds, np.int64))
    st = torch.from_numpy(np.asarray(severities, np.float32))
    layers = [nn.Linear(x.shape[1], hidden), nn.Linear(hidden, hidden)]
    layers.append(nn.Linear(hidden, len(KINDS) + 1))
    with torch.no_grad():
        for layer in layers:
            nn.init.kaiming_uniform_(layer.weight, a=5**0.5, generator=g)
            layer.bias.zero_()
    net = nn.Sequential(layers[0], nn.ReLU(), layers[1], nn.ReLU(), layers[2])
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=1e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        out = net(xt)
        loss = nn.functional.cross_entropy(out[:, : len(KINDS)], kt)
        loss = loss + 4.0 * nn.functional.mse_loss(torch.sigmoid(out[:, -1]), st)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    weights = [
        (layer.weight.detach().numpy().T.copy(), layer.bias.detach().numpy().copy())
        for layer in layers
    ]
    return HeadHealth(mean.astype(np.float32), std.astype(np.float32), weights)
