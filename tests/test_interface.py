"""One interface: the shared flags agree across commands, one spelling per flag, no package
imports one that imports it back, and each command's config matches its library function."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
from pathlib import Path

import pytest

from geomprompt.cli import build_parser
from geomprompt.config import add_config_arguments, config_from_args, option

SRC = Path(__file__).resolve().parents[1] / "src" / "geomprompt"

#: The vocabulary every command shares: where a command takes one of these, it must take it with
#: the same name, type, default and value set as every other command.
SHARED = (
    "--config",
    "--data",
    "--out",
    "--device",
    "--precision",
    "--seed",
    "--workers",
    "--segmenter",
    "--segmenter-checkpoint",
    "--prompt-checkpoint",
    "--recovery-checkpoint",
)


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _stated_default(sub: argparse.ArgumentParser, action: argparse.Action) -> str:
    """The default a command's ``--help`` states for ``action`` (``(required)`` -> none)."""
    text = re.sub(r"\s+", "", sub.format_help())  # argparse wraps lines, even inside words
    line = re.sub(r"\s+", " ", action.help or "")
    assert line and line.replace(" ", "") in text, f"{action.option_strings} is not in --help"
    m = re.search(r"\((?:default: ([^)]*)|(required))\)$", line)
    assert m, f"--help of {action.option_strings} states no default: {line!r}"
    return "none" if m.group(2) else m.group(1)


def _describe(action: argparse.Action) -> tuple:
    kind = getattr(action.type, "kind", None)
    if isinstance(action, argparse.BooleanOptionalAction):
        kind = "bool"
    elif hasattr(action, "item"):  # a list flag: one comma-separated token
        kind = f"list[{action.item.__name__}]"
    return kind, tuple(action.choices) if action.choices else None


def test_every_command_builds_its_flags_from_a_config():
    commands = _subparsers()
    assert {"train", "train-segmenter", "eval", "sweep", "bench", "predict", "export", "synth",
            "report", "models", "demo", "reproduce"} <= set(commands)  # fmt: skip
    for name, sub in commands.items():
        flags = {s for a in sub._actions for s in a.option_strings}
        assert "--config" in flags, f"geomprompt {name} takes no --config FILE"


def test_shared_flags_have_one_name_type_default_and_value_set():
    seen: dict[str, dict[tuple, list[str]]] = {}
    for name, sub in _subparsers().items():
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in SHARED or action.help == argparse.SUPPRESS:
                    continue
                key = (*_describe(action), _stated_default(sub, action))
                seen.setdefault(flag, {}).setdefault(key, []).append(name)
    for flag, variants in seen.items():
        assert len(variants) == 1, f"{flag} differs between commands: {variants}"
    # the values the vocabulary promises
    assert list(seen["--device"]) == [("str", None, "auto")]
    assert list(seen["--precision"]) == [("str", ("auto", "fp32", "bf16", "fp16"), "auto")]
    assert list(seen["--seed"]) == [("int", None, "0")]
    assert list(seen["--workers"]) == [("int", None, "2")]
    assert {"train", "eval", "sweep", "bench", "predict", "demo"} <= set(
        next(iter(seen["--device"].values()))
    )


def _parse(argv: list[str]):
    parser = build_parser()
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    "argv",
    [
        ["eval", "--output", "r.json"],
        ["eval", "--no-amp"],
        ["sweep", "--prompt-checkpoint", "rec"],
        ["train", "--amp", "none"],
        ["train", "--method", "prompt"],
        ["train", "--scales", "0.5", "1.0"],
        ["bench", "--dtype", "bf16"],
        ["bench", "--output", "b.json"],
        ["bench", "--dformer-checkpoint", "f.pth"],
        ["synth", "--workers", "3"],
        ["synth", "out_dir"],
    ],
)
def test_one_spelling_per_flag(argv, capsys):
    """Only the flags ``--help`` lists are taken: other spellings are usage errors."""
    with pytest.raises(SystemExit) as exc:
        _parse(argv)
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_lists_are_one_comma_separated_token():
    args = _parse(["sweep", "--severities", "0.1,0.5", "--corruptions", "noise,hole"])
    assert args.severities == [0.1, 0.5] and args.corruptions == ["noise", "hole"]
    with pytest.raises(SystemExit):
        _parse(["sweep", "--severities", "0.1,high"])


def test_config_file_then_flags(tmp_path):
    from geomprompt.evaluation.config import EvalConfig

    path = tmp_path / "eval.yaml"
    path.write_text("data: D\nsegmenter: dformer_tiny\nsegmenter_checkpoint: S\nseed: 3\n"
                    "depth_source: gt\nout: r.json\nscales: [0.5, 1.0]\n")  # fmt: skip
    cfg = config_from_args(_parse(["eval", "--config", str(path), "--seed", "5"]), EvalConfig)
    assert (cfg.data, cfg.seed, cfg.scales, cfg.precision) == ("D", 5, [0.5, 1.0], "auto")
    path.write_text("seed: many\n")
    with pytest.raises(ValueError, match="seed: expected a number"):
        config_from_args(_parse(["eval", "--config", str(path)]), EvalConfig)
    with pytest.raises(ValueError, match="--data is required"):
        config_from_args(_parse(["eval", "--out", "r.json"]), EvalConfig)


def test_fields_become_flags_on_a_toy_config():
    @dataclasses.dataclass
    class Toy:
        size: int = option(3, "a size")
        fast: bool = option(False, "a switch")
        scales: list[float] = option([1.0], "scales")

    p = argparse.ArgumentParser()
    add_config_arguments(p, Toy)
    args = p.parse_args(["--size", "7", "--fast", "--scales", "0.5,1"])
    assert config_from_args(args, Toy) == Toy(7, True, [0.5, 1.0])
    assert config_from_args(p.parse_args([]), Toy) == Toy()
    assert "(default: 3)" in p.format_help() and "(default: 1.0)" in p.format_help()


def test_eval_config_is_evaluate_s_signature():
    """Every option of ``geomprompt eval`` is a keyword of ``evaluate`` with the same default."""
    from geomprompt.evaluation.config import EvalConfig
    from geomprompt.evaluation.evaluate import evaluate

    params = inspect.signature(evaluate).parameters
    cli_only = {"out", "config", "force"}
    # deliberate: the library reads images in-process unless asked (a notebook or the demo's
    # one-thread jobs should not spawn loader processes); the command's default is 2. The
    # command reads --segmenter from the checkpoint when it is not given; evaluate() takes it
    own_default = {"workers", "segmenter"}
    for f in dataclasses.fields(EvalConfig):
        if f.name in cli_only:
            continue
        assert f.name in params, f"EvalConfig.{f.name} is not a keyword of evaluate()"
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if f.metadata.get("required") or f.name in own_default:
            continue
        assert params[f.name].default == default, f"default of {f.name} differs"


# ------------------------------------------------------------------------ import graph
def _unit(module: str) -> str | None:
    """``geomprompt.evaluation.sweep`` -> ``evaluation``; ``geomprompt.config`` -> ``config``."""
    parts = module.split(".")
    if parts[0] != "geomprompt" or len(parts) < 2:
        return None
    return parts[1]


def _import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in SRC.rglob("*.py"):
        rel = path.relative_to(SRC.parent).with_suffix("")
        module = ".".join(rel.parts)
        here = _unit(module.removesuffix(".__init__"))
        if here is None:
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):  # function-level imports count too
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for name in names:
                there = _unit(name)
                if there and there != here:
                    graph.setdefault(here, set()).add(there)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_package_imports_one_that_imports_it_back():
    graph = _import_graph()
    assert "evaluation" in graph and "models" in graph  # the walk sees the package
    cycle = _cycle(graph)
    assert cycle is None, f"import cycle between packages: {' -> '.join(cycle)}"


def test_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": {"c"}}) is None


def test_docstrings_cite_nothing_outside_the_project():
    offenders = [
        str(p.relative_to(SRC))
        for p in SRC.rglob("*.py")
        if re.search(r"REFERENCE\.md|paper/geomprompt\.tex|\.\./shared", p.read_text())
    ]
    assert offenders == []
