"""Routing inside :class:`~geomprompt.predict.Pipeline`: ``route="auto"`` or a forced route.

:func:`check_route` says, before any image, which flag a forced route needs;
:func:`route_frame` judges one frame's depth and returns the
:class:`~geomprompt.routing.router.RouteDecision` the pipeline then runs. Bad depth (NaN/inf,
all zero, constant, 16-bit millimetres, another size than the image, undecodable) is a health
verdict with its reason, never an exception.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geomprompt.routing.policy import ROUTE_FLAGS, ROUTES

__all__ = ["ROUTE_CHOICES", "check_route", "route_frame"]

#: ``route=`` / ``--route`` values.
ROUTE_CHOICES: tuple[str, ...] = ("auto", *ROUTES)


def check_route(route: str | None, has_prompt: bool, has_recovery: bool) -> None:
    """A ``ValueError`` naming the flag to add when ``route`` needs a module not loaded."""
    if route is None:
        return
    if route not in ROUTE_CHOICES:
        raise ValueError(f"--route {route!r}: choose one of {', '.join(ROUTE_CHOICES)}")
    if route == "recovery" and not has_recovery:
        raise ValueError(
            f"--route recovery needs a GeomPrompt-Recovery checkpoint: add "
            f"{ROUTE_FLAGS['recovery']} (a folder written by `geomprompt train --method recovery`)"
        )
    if route == "geomprompt" and not has_prompt:
        raise ValueError(
            f"--route geomprompt needs a GeomPrompt checkpoint: add {ROUTE_FLAGS['geomprompt']} "
            "(a folder written by `geomprompt train --method geomprompt`)"
        )
    if route == "auto" and not (has_prompt or has_recovery):
        raise ValueError(
            "--route auto chooses between the sensor depth, Recovery and GeomPrompt: add "
            "--prompt-checkpoint and/or --recovery-checkpoint"
        )


def route_frame(pipe: Any, depth: Any, hw: tuple[int, int], sequence: bool = False) -> Any:
    """The route of one frame for a pipeline with ``route`` set.

    Args:
        pipe: the :class:`~geomprompt.predict.Pipeline` (its ``route``, ``router``, modules).
        depth: the frame's raw depth or ``None``.
        hw: the image's ``(H, W)``.
        sequence: the frame continues a video (hysteresis).

    Returns:
        A :class:`~geomprompt.routing.router.RouteDecision` whose ``depth_u8`` is what the
        sensor / Recovery routes get (zeros, noted in the reason, when no depth is usable).
    """
    from geomprompt.routing.router import RouteDecision

    available = ("sensor",)
    available += ("recovery",) if pipe.recovery is not None else ()
    available += ("geomprompt",) if pipe.prompt is not None else ()
    router = pipe.router
    if pipe.route == "auto":
        decision = router.decide(depth, hw, available, sequence)
    else:
        if pipe.route == "sensor" and depth is None:
            raise ValueError(
                "--route sensor feeds the depth as it is, but no depth was given: pass --depth "
                "(or --route geomprompt)"
            )
        health, u8 = router.health(depth, hw)
        _, expected = router.policies[router.estimator].route(health.kind, health.severity)
        decision = RouteDecision(pipe.route, health, expected, pipe.route, u8)
    if decision.route != "geomprompt" and decision.depth_u8 is None:
        decision.depth_u8 = np.zeros(hw, np.uint8)
        decision.health.reason += "; the sensor / Recovery route got all-zero depth"
    return decision
