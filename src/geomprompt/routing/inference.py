"""Running a route: ``route="auto"`` or a forced route, and the forward of each route.

:func:`check_route` says, before any image, which flag a forced route needs;
:func:`route_frame` judges one frame's depth and returns the
:class:`~geomprompt.routing.router.RouteDecision` the pipeline then runs;
:func:`segmenter_inputs` / :func:`route_logits` are the one forward of a route (sensor depth,
GeomPrompt-Recovery or GeomPrompt into the frozen segmenter) that evaluation, the stream and
the ``auto`` depth source share. Bad depth (NaN/inf,
all zero, constant, 16-bit millimetres, another size than the image, undecodable) is a health
verdict with its reason, never an exception.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from geomprompt.routing.policy import ROUTE_FLAGS, ROUTES

if TYPE_CHECKING:
    from torch import Tensor

    from geomprompt.models.geomprompt import PromptOutput

__all__ = [
    "ROUTE_CHOICES",
    "check_route",
    "route_frame",
    "route_logits",
    "route_prompt",
    "segmenter_inputs",
]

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
        # In a stream (a video, a recording) a frame without depth is the sensor failing: the
        # sensor route then feeds what a missing depth is (zeros, said in the reason).
        if pipe.route == "sensor" and depth is None and not sequence:
            raise ValueError(
                "--route sensor feeds the depth as it is, but no depth was given: pass --depth "
                "(or --route geomprompt)"
            )
        health, u8 = router.health(depth, hw)
        _, expected = router.policies[router.estimator].route(health.kind, health.severity)
        why = f"{pipe.route}: the route was set (--route {pipe.route})"
        decision = RouteDecision(pipe.route, health, expected, pipe.route, u8, why)
    if decision.route != "geomprompt" and decision.depth_u8 is None:
        decision.depth_u8 = np.zeros(hw, np.uint8)
        decision.health.reason += "; the sensor / Recovery route got all-zero depth"
    return decision


def route_prompt(
    route: str, rgb: Tensor, depth_u8: Tensor | None, prompt: Any = None, recovery: Any = None
) -> PromptOutput:
    """The prompt module's output on a ``recovery`` or ``geomprompt`` route.

    Args:
        route: ``recovery`` (GeomPrompt-Recovery on the RGB and the depth) or ``geomprompt``
            (GeomPrompt on the RGB alone).
        rgb: ``(B,3,H,W)`` ImageNet-normalised RGB, ``H, W`` multiples of 32.
        depth_u8: ``(B,1,H,W)`` depth on the 8-bit scale (0..255; read by ``recovery`` only).
        prompt, recovery: the GeomPrompt and GeomPrompt-Recovery modules.

    Returns:
        ``(prompt (B,3,H,W) normalised, delta (B,1,H/8,W/8), raw (B,3,H,W) 0..255)``.
    """
    if route == "recovery":
        if recovery is None or depth_u8 is None:
            raise ValueError("the recovery route needs the Recovery module and a depth map")
        return recovery.forward_u8(rgb, depth_u8)
    if route == "geomprompt":
        if prompt is None:
            raise ValueError("the geomprompt route needs the GeomPrompt module")
        return prompt(rgb)
    raise ValueError(f"route {route!r} runs no prompt module (recovery or geomprompt do)")


def segmenter_inputs(
    route: str,
    segmenter: Any,
    rgb: Tensor,
    depth_u8: Tensor | None,
    prompt: Any = None,
    recovery: Any = None,
) -> tuple[Tensor, Tensor]:
    """The frozen segmenter's two inputs on ``route``, in its family's convention.

    Args:
        route: ``sensor`` (the depth as it is), ``recovery`` or ``geomprompt``.
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        rgb: ``(B,3,H,W)`` ImageNet-normalised RGB, ``H, W`` multiples of 32.
        depth_u8: ``(B,1,H,W)`` depth on the 8-bit scale, or ``None`` (``geomprompt`` only).
        prompt, recovery: the GeomPrompt and GeomPrompt-Recovery modules.

    Returns:
        ``(rgb_in (B,3,H,W), depth_in (B,3,H,W))`` for ``segmenter.forward_native``.
    """
    if route == "sensor":
        if depth_u8 is None:
            raise ValueError("the sensor route needs a depth map")
        depth_in = segmenter.depth_input_from_u8(depth_u8)
    else:
        out = route_prompt(route, rgb, depth_u8, prompt, recovery)
        depth_in = segmenter.depth_input_from_prompt(out[0])
    return segmenter.rgb_input(rgb), depth_in


def route_logits(
    route: str,
    segmenter: Any,
    rgb: Tensor,
    depth_u8: Tensor | None,
    prompt: Any = None,
    recovery: Any = None,
) -> Tensor:
    """The frozen segmenter's native logits on ``route`` (arguments as
    :func:`segmenter_inputs`): DFormer ``(B,K,H,W)``; GeminiFusion the ensemble at ``H/4 x W/4``.
    DFormer draws its NMF bases from the torch RNG: seed it before the call."""
    return segmenter.forward_native(
        *segmenter_inputs(route, segmenter, rgb, depth_u8, prompt, recovery)
    )
