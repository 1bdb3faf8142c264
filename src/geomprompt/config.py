"""Configs behind every command: dataclasses whose fields are both CLI flags and YAML keys.

Every ``geomprompt`` command is a dataclass here and a plain library function elsewhere. The
flags are made from the fields (:func:`add_config_arguments`), so one field spells one flag the
same way in every command; ``--config FILE.yaml`` loads a mapping of field names and flags given on
the command line override it (:func:`config_from_args`); the resolved config is written next to
every result (:func:`write_config`).

The shared vocabulary (:func:`data_field`, :func:`out_field`, :func:`device_field`, ...) is defined
once below: the same name, type, default and value set wherever a command takes it. Lists are one
token of comma-separated values (``--scales 0.5,0.75,1``).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import field, fields
from pathlib import Path
from typing import Any, Union, get_args, get_origin

import yaml

from geomprompt.names import dump_header, flag
from geomprompt.outputs import writable

__all__ = [
    "add_config_arguments",
    "check_config",
    "command_of",
    "config_from_args",
    "config_from_mapping",
    "config_differences",
    "config_from_yaml_text",
    "data_field",
    "device_field",
    "dump_yaml",
    "flag",
    "given",
    "load_yaml",
    "option",
    "own_output",
    "out_field",
    "force_field",
    "precision_field",
    "prompt_checkpoint_field",
    "recovery_checkpoint_field",
    "seed_field",
    "segmenter_checkpoint_field",
    "segmenter_field",
    "to_flags",
    "workers_field",
    "write_config",
    "writable",
    "written_by",
]


#: ``--precision`` values: ``auto`` is float16 autocast on CUDA and float32 elsewhere.
PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def option(
    default: Any,
    help: str,
    *,
    choices: Sequence[Any] | None = None,
    required: bool = False,
    positional: bool = False,
    metavar: str | None = None,
    repeatable: bool = False,
) -> Any:
    """A config field: its default, its ``--help`` line and its flag's options.

    ``positional=True`` also takes the value as a positional argument; ``repeatable=True`` (a
    list) takes one item per use of the flag (``--x A=1 --x B=2``) instead of ``A,B``.
    """
    meta = {
        "help": help,
        "choices": tuple(choices) if choices is not None else None,
        "required": required,
        "positional": positional,
        "metavar": metavar,
        "repeatable": repeatable,
    }
    if isinstance(default, (list, dict, tuple)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------- the shared vocabulary
def data_field(required: bool = True, help: str = "", **kw: Any) -> Any:
    """``--data``: a dataset folder in the SUN RGB-D / NYUv2 layout."""
    text = help or "dataset folder in the SUN RGB-D / NYUv2 layout"
    return option(None, text, required=required, **kw)


def out_field(help: str, required: bool = True, **kw: Any) -> Any:
    """``--out``: the file or folder a command writes."""
    return option(None, help, required=required, **kw)


def force_field(help: str = "replace the files an earlier run left at --out", **kw: Any) -> Any:
    """``--force``: replace what exists at ``--out`` (never an input; docs/outputs.md)."""
    return option(False, help, **kw)


def device_field(**kw: Any) -> Any:
    """``--device auto|cpu|cuda[:N]`` (``auto``: this process's GPU when there is one)."""
    return option("auto", "auto (a GPU when there is one), cpu, cuda or cuda:N", **kw)


def precision_field(**kw: Any) -> Any:
    """``--precision auto|fp32|bf16|fp16`` (``auto``: float16 autocast on CUDA, fp32 on a CPU)."""
    return option(
        "auto",
        "auto (fp16 autocast on CUDA, fp32 on a CPU), fp32, bf16 or fp16 (CUDA) autocast",
        choices=PRECISIONS,
        **kw,
    )


def seed_field(help: str = "seed", **kw: Any) -> Any:
    """``--seed``: one default (0) everywhere."""
    return option(0, help, **kw)


def workers_field(**kw: Any) -> Any:
    """``--workers``: data-loader processes."""
    return option(2, "data-loader worker processes", **kw)


#: ``--segmenter`` of the commands that read it from the checkpoints when it is not given.
RECORDED = (
    "frozen segmenter, a registered name, e.g. dformer_base (`geomprompt models`); none: the "
    "model --segmenter-checkpoint records (ours), else the one the prompt checkpoint was "
    "trained for; an official .pth needs it"
)


def segmenter_field(required: bool = False, help: str = "", **kw: Any) -> Any:
    """``--segmenter``: a registered frozen segmenter (``geomprompt models``)."""
    text = help or "frozen segmenter: a registered name, e.g. dformer_base (`geomprompt models`)"
    return option(None, text, required=required, **kw)


def segmenter_checkpoint_field(required: bool = False, help: str = "", **kw: Any) -> Any:
    """``--segmenter-checkpoint``: an official file, one of ours or a run folder."""
    text = help or "the segmenter's weights: official .pth, one of our checkpoints or a run folder"
    return option(None, text, required=required, **kw)


def _module_checkpoint(what: str, required: bool, help: str, **kw: Any) -> Any:
    text = help or f"{what} checkpoint: a checkpoint folder, its weights file or a run folder"
    return option(None, text, required=required, **kw)


def prompt_checkpoint_field(required: bool = False, help: str = "", **kw: Any) -> Any:
    """``--prompt-checkpoint``: a GeomPrompt module (checkpoint folder, file or run folder)."""
    return _module_checkpoint("GeomPrompt", required, help, **kw)


def recovery_checkpoint_field(required: bool = False, help: str = "", **kw: Any) -> Any:
    """``--recovery-checkpoint``: a GeomPrompt-Recovery module."""
    return _module_checkpoint("GeomPrompt-Recovery", required, help, **kw)


# ------------------------------------------------------------------------------ flags
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _kind(tp: Any) -> tuple[type, type | None]:
    """``(kind, item)`` of a field type: ``int | None`` -> ``(int, None)``, ``list[float]`` ->
    ``(list, float)``."""
    origin = get_origin(tp)
    if origin in (Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _kind(args[0])
    if origin in (list, tuple) or tp in (list, tuple):
        args = get_args(tp)
        return list, (args[0] if args else float)
    return tp, None


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _show(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value) if value else "none"
    return "none" if value is None else str(value)


def _parse_item(kind: type, flag: str) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{flag}: expected {kind.__name__} values, got {text!r}"
            ) from None

    parse.kind = kind.__name__  # type: ignore[attr-defined]  # read by the interface test
    return parse


class _ListAction(argparse.Action):
    """One token of comma-separated values (``--severities 0.1,0.5,0.9``)."""

    def __init__(self, *args: Any, item: type = float, **kwargs: Any) -> None:
        self.item = item
        super().__init__(*args, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        parse = _parse_item(self.item, option_string or self.dest)
        try:
            items = [parse(v) for v in values.split(",") if v.strip()]
        except argparse.ArgumentTypeError as err:
            parser.error(str(err))
        setattr(namespace, self.dest, items)


def add_config_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One flag per field of ``cls`` (argparse default ``None`` = not given, so YAML values
    survive), and ``--config``.

    The field's own default is shown in its help as ``(default: X)``; required ones say
    ``(required)``.
    """
    parser.add_argument(
        "--config", metavar="FILE", help="YAML file of settings; flags override it (default: none)"
    )
    hints = _hints(cls)
    for f in fields(cls):
        if f.name.startswith("_"):
            continue
        kind, item = _kind(hints[f.name])
        meta = dict(f.metadata)
        default = _default(f)
        suffix = "(required)" if meta.get("required") else f"(default: {_show(default)})"
        help_text = f"{meta.get('help', '')} {suffix}".strip()
        name_flag = flag(f.name)
        common: dict[str, Any] = {"default": None, "help": help_text, "dest": f.name}
        if meta.get("positional"):
            parser.add_argument(
                f"_{f.name}_positional",
                nargs="*" if kind is list else "?",
                default=None,
                metavar=meta.get("metavar") or f.name.upper(),
                help=help_text,
            )
        if kind is bool:
            parser.add_argument(name_flag, action=argparse.BooleanOptionalAction, **common)
        elif kind is list and meta.get("repeatable"):
            metavar = meta.get("metavar") or "VALUE"
            parser.add_argument(name_flag, action="append", metavar=metavar, **common)
        elif kind is list:
            parser.add_argument(
                name_flag,
                action=_ListAction,
                item=item or float,
                metavar="A,B,...",
                **common,
            )
        else:
            parser.add_argument(
                name_flag,
                type=_parse_item(kind, name_flag),
                choices=meta.get("choices"),
                metavar=meta.get("metavar"),
                **common,
            )


def config_from_args(args: argparse.Namespace, cls: type) -> Any:
    """Defaults, then the ``--config`` YAML, then the flags given; checks required fields and
    choices. A positional field (``geomprompt report A.json B.json``) counts as its flag."""
    values: dict[str, Any] = {}
    if getattr(args, "config", None):
        values.update(load_yaml(args.config, cls))
    for f in fields(cls):
        positional = getattr(args, f"_{f.name}_positional", None)
        if positional not in (None, []):
            values[f.name] = positional
        flag_value = getattr(args, f.name, None)
        if flag_value is not None:
            values[f.name] = flag_value
    cfg = config_from_mapping(values, cls)
    own_output(cfg)
    return cfg


def config_from_mapping(values: dict[str, Any], cls: type) -> Any:
    """``cls(**values)`` with required fields and choices checked (errors name the flag)."""
    unknown = sorted(set(values) - {f.name for f in fields(cls)})
    if unknown:
        import difflib

        names = [f.name for f in fields(cls)]
        close = {u: difflib.get_close_matches(u, names, n=1) for u in unknown}
        hints = ", ".join(f"{u} (did you mean {c[0]}?)" if c else u for u, c in close.items())
        raise ValueError(f"unknown setting(s) {hints}; valid ones: {', '.join(names)}")
    cfg = cls(**values)
    cfg._given = frozenset(values)  # read by given(): checks of flags that conflict
    for f in fields(cls):
        value = getattr(cfg, f.name)
        if f.metadata.get("required") and value in (None, "", []):
            raise ValueError(f"{flag(f.name)} is required ({f.metadata['help']})")
        choices = f.metadata.get("choices")
        if choices and value is not None and value not in choices:
            raise ValueError(f"{flag(f.name)} {value!r}: choose one of {', '.join(choices)}")
    return check_config(cfg)


def check_config(cfg: Any) -> Any:
    """Run ``cfg.check()`` when its class defines one, and return ``cfg``.

    A config dataclass may define ``check(self) -> None`` that raises a ``ValueError`` naming
    the flag, the value expected and what to write (ranges, values that depend on each other).
    :func:`config_from_mapping` calls it, so every command checks its flags and ``--config``
    YAML before any work; a command's library function may call it again for configs built in
    code. It reads no files: checks of paths belong to the command.
    """
    check = getattr(cfg, "check", None)
    if callable(check):
        check()
    return cfg


# ------------------------------------------------------------------------------- YAML
def load_yaml(path: str | Path, cls: type) -> dict[str, Any]:
    """Read a YAML config and check its keys and value types against ``cls``."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--config {path} is a folder; expected a YAML file of settings")
    if not path.is_file():
        raise FileNotFoundError(f"--config {path} does not exist; expected a YAML file of settings")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"{path} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping of settings, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{path}: unknown settings {unknown}; valid ones: {sorted(known)}")
    hints = _hints(cls)
    return {k: _typed_value(path, k, v, *_kind(hints[k])) for k, v in data.items()}


def _typed_value(path: Path, key: str, value: Any, kind: type, item: type | None = None) -> Any:
    """``value`` as the field's type, or a ValueError naming the file and key.

    PyYAML reads ``3e-5`` (no dot) as a string, so numbers written that way are converted.
    """

    def bad(expected: str) -> ValueError:
        return ValueError(
            f"{path}: {key}: expected {expected}, got {value!r} ({type(value).__name__})"
        )

    if value is None:
        return None
    if kind is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if kind in (int, float):
        if isinstance(value, bool):
            raise bad(f"a number ({kind.__name__})")
        try:
            number = float(value) if isinstance(value, str) else value
        except ValueError:
            raise bad(f"a number ({kind.__name__})") from None
        if not isinstance(number, (int, float)):
            raise bad(f"a number ({kind.__name__})")
        if kind is int:
            if not float(number).is_integer():
                raise bad("a whole number")
            return int(number)
        return float(number)
    if kind is list:
        if isinstance(value, str):
            value = [v for v in value.split(",") if v.strip()]
        if not isinstance(value, list):
            raise bad("a list, e.g. [0.75, 1.0, 1.25]")
        sub = item or float
        return [_typed_value(path, f"{key}[{i}]", v, sub) for i, v in enumerate(value)]
    if kind is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise bad("a string")
        return str(value)
    return value


_HEADER_RE = re.compile(r"# geomprompt ([\w.-]+): the resolved settings")


def command_of(cls: type) -> str:
    """The command a config class is for (``SynthConfig`` -> ``synth``), read from its
    docstring (which starts with ````geomprompt CMD````); the class name for other classes."""
    found = re.match(r"\s*``geomprompt ([\w-]+)", cls.__dict__.get("__doc__") or "")
    return found.group(1) if found else cls.__name__


def dump_yaml(cfg: Any) -> str:
    """``cfg`` as YAML text, headed by a comment naming its command (:func:`written_by`)."""
    header = dump_header(command_of(type(cfg)))
    return header + yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False)


def written_by(path: str | Path, cls: type) -> str | None:
    """The command whose settings the config file ``path`` holds when it is not ``cls``'s
    command; ``None`` when it is (or ``path`` is no readable mapping). A file without our
    header counts as ``cls``'s unless it has keys ``cls`` does not know."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return None
    header = _HEADER_RE.match(text)
    if header:
        return None if header.group(1) == command_of(cls) else header.group(1)
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    if isinstance(data, dict) and set(data) - {f.name for f in fields(cls)}:
        return "another command"
    return None


def given(cfg: Any) -> frozenset[str]:
    """The fields of ``cfg`` set explicitly (a flag or a ``--config`` key), when ``cfg`` was
    made by :func:`config_from_args` / :func:`config_from_mapping`; else empty."""
    return getattr(cfg, "_given", frozenset())


def config_from_yaml_text(text: str, cls: type) -> Any:
    """A config from YAML text written by :func:`dump_yaml` (unknown keys ignored)."""
    data = yaml.safe_load(text) or {}
    known = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in known})


# ---------------------------------------------------------------------------- outputs
#: What marks a folder as a dataset or a training run (see :func:`own_output`), and the
#: commands that write each.
_FOLDER_KINDS = (
    ("a training run folder (best/, last/)", ("best", "last", ".last.old"), ("train", "train-segmenter")),
    ("a dataset folder (RGB/, Depth/, train.txt)", ("RGB", "train.txt", "test.txt"), ("synth",)),
)  # fmt: skip


def own_output(cfg: Any) -> None:
    """``cfg.out`` (when ``cfg`` has one) can be written and is this command's to write: its
    name fits the file system, the nearest existing folder above it is writable, and it holds
    no other command's results (a dataset, a training run, a ``config.yaml`` written by
    another command); else a ``ValueError`` naming ``--out``. Then the rules of
    :func:`geomprompt.outputs.check_outputs`: no output over or inside an input or a training
    run, no existing file replaced without ``--force``."""
    out = getattr(cfg, "out", None)
    if not out:
        return
    p = Path(out)
    writable("--out", p)
    command = command_of(type(cfg))
    if p.is_dir():
        for what, markers, commands in _FOLDER_KINDS:
            if command not in commands and any((p / m).exists() for m in markers):
                raise ValueError(
                    f"--out {p} is {what}, which `geomprompt {command}` does not write: choose "
                    "a new folder (nothing there was changed)"
                )
    config = p / "config.yaml" if p.is_dir() else p.with_suffix(".config.yaml")
    other = written_by(config, type(cfg)) if config.is_file() else None
    if other is not None:
        whose = "another command" if other == "another command" else f"`geomprompt {other}`"
        raise ValueError(
            f"--out {p} holds the results of {whose} ({config}), which `geomprompt {command}` "
            "would overwrite: choose a new --out (nothing there was changed)"
        )
    from geomprompt.outputs import check_outputs

    check_outputs(cfg, command)


def _same(a: Any, b: Any) -> bool:
    """Equal settings; two paths are equal when they name the same file."""
    if a == b:
        return True
    if isinstance(a, str) and isinstance(b, str):
        return Path(a).expanduser().resolve() == Path(b).expanduser().resolve()
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b):
        return all(_same(x, y) for x, y in zip(a, b))
    return False


def config_differences(
    path: str | Path, cfg: Any, ignore: Sequence[str] = (), now: str = "now"
) -> list[str]:
    """The fields (but ``ignore``) whose value in the config file ``path`` (as
    :func:`write_config` wrote it) differs from ``cfg``'s, as ``"--flag OLD there, NEW now"``
    (``now``: how the message names ``cfg``); empty when ``path`` does not exist."""
    path = Path(path)
    if not path.is_file():
        return []
    written = config_from_yaml_text(path.read_text(), type(cfg))
    out = []
    for f in fields(cfg):
        if f.name in ignore or f.name.startswith("_"):
            continue
        old, new = getattr(written, f.name), getattr(cfg, f.name)
        if not _same(old, new):
            out.append(f"{flag(f.name)} {_show(old)} there, {_show(new)} {now}")
    return out


def write_config(cfg: Any, path: str | Path) -> Path:
    """Write the resolved ``cfg`` as YAML to ``path``, atomically; a ``path`` that holds
    another command's settings is refused (``FileExistsError``), never replaced."""
    from geomprompt.utils import atomic_write

    other = written_by(path, type(cfg)) if Path(path).is_file() else None
    if other is not None:
        raise FileExistsError(
            f"{path} holds the settings of `geomprompt {other}`, not of "
            f"`geomprompt {command_of(type(cfg))}`: write to another --out"
        )

    text = dump_yaml(cfg)
    return atomic_write(path, lambda p: p.write_text(text))


def to_flags(cfg: Any, always: Sequence[str] = ()) -> list[str]:
    """The command-line flags that rebuild ``cfg``: fields that differ from their defaults, plus
    ``always``; ready for ``shlex.join``."""
    parts: list[str] = []
    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if f.name not in always and value == _default(f):
            continue
        if value is None:
            continue
        name_flag = flag(f.name)
        if isinstance(value, bool):
            parts.append(name_flag if value else "--no-" + f.name.replace("_", "-"))
        elif isinstance(value, (list, tuple)):
            parts += [name_flag, ",".join(str(v) for v in value)]
        else:
            parts += [name_flag, str(value)]
    return parts
