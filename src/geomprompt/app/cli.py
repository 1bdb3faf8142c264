"""``geomprompt app``: serve the web app (the frame explorer and the stream player).

    geomprompt app --demo demo_out                       # a finished `geomprompt demo` folder
    geomprompt app --segmenter-checkpoint runs/seg --prompt-checkpoint runs/gp \
        --recovery-checkpoint runs/rec --router runs/router --data scenes

It serves on 127.0.0.1 (this machine only) unless ``--host`` says otherwise; ``--port 0``
takes a free port. The line ``serving on http://HOST:PORT`` says where, once it serves.
"""

from __future__ import annotations

import argparse
import os
import socket
from typing import Any

from geomprompt.app.config import LOCAL_HOST, AppConfig
from geomprompt.config import add_config_arguments, config_from_args

__all__ = ["COMMANDS", "check_address", "free_port", "host_warning", "serve"]


def free_port(host: str = LOCAL_HOST) -> int:
    """A port nothing listens on at ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_address(host: str, port: int) -> None:
    """``host`` names this machine and ``port`` is free on it (``0``: any free port), said as
    one ``ValueError`` before anything loads: an unknown name, an address of another machine,
    a port in use or one that needs other rights."""
    import errno

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError):
        raise ValueError(
            f"--host {host}: no such host name or address; use {LOCAL_HOST} (this machine "
            "only), 0.0.0.0 (every network of this machine) or one of its addresses"
        ) from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as s:
        try:
            s.bind(address)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise ValueError(
                    f"--port {port} on {host} is in use (another program serves there): choose "
                    "another --port, or --port 0 for a free one"
                ) from None
            if err.errno == errno.EADDRNOTAVAIL:
                raise ValueError(
                    f"--host {host} is not an address of this machine, so the app cannot serve "
                    f"there: use {LOCAL_HOST}, 0.0.0.0 or one of this machine's addresses"
                ) from None
            raise ValueError(
                f"--host {host} --port {port}: cannot serve there ({err.strerror})"
            ) from None


def host_warning(host: str) -> str | None:
    """What to say when ``host`` serves beyond this machine, else ``None``."""
    if host in (LOCAL_HOST, "localhost", "::1"):
        return None
    return (
        f"--host {host}: the app is reachable from other machines that can reach this one, "
        "and anyone who reaches it can use it (127.0.0.1, the default, serves this machine only)"
    )


def serve(cfg: AppConfig, block: bool = True) -> tuple[Any, str]:
    """Load what ``cfg`` names and serve the page; returns ``(page, url)``.

    Args:
        block: wait until interrupted (Ctrl-C); ``False`` returns once it serves (the caller
            closes it with ``page.close()``).
    """
    from geomprompt import checks
    from geomprompt.app.explorer import Explorer
    from geomprompt.app.models import demo_sources, load_models
    from geomprompt.app.page import build_page, theme
    from geomprompt.app.player import StreamPlayer
    from geomprompt.config import check_config
    from geomprompt.extras import require

    check_config(cfg)
    check_address(cfg.host, cfg.port)
    if cfg.demo is not None:
        demo_sources(cfg.demo, cfg.demo_segmenter)  # an unfinished demo: one line, before loading
    os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
    require("gradio", "geomprompt app")
    note = host_warning(cfg.host)
    if note:
        checks.warn("app", note)
    models = load_models(cfg)
    explorer = Explorer(models, cfg.cache)
    player = StreamPlayer(explorer, cfg.stream_frames, cfg.seed, cfg.burst)
    page = build_page(explorer, player)
    page.queue(default_concurrency_limit=4)  # the models run one frame at a time (a lock)
    port = cfg.port or free_port(cfg.host)
    page.launch(
        server_name=cfg.host,
        server_port=port,
        prevent_thread_lock=True,
        quiet=True,
        show_error=False,
        theme=theme(),
    )
    url = f"http://{cfg.host}:{port}"
    print(f"geomprompt app: serving on {url} (Ctrl-C stops it)", flush=True)
    if block:
        page.block_thread()
    return page, url


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, AppConfig)


def _run(args: argparse.Namespace) -> int:
    serve(config_from_args(args, AppConfig))
    return 0


COMMANDS = {
    "app": (
        "a local web app: break a frame's depth and watch each route repair it",
        _add,
        _run,
    ),
}
