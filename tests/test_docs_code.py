"""The code in README.md and docs/*.md runs, so the docs cannot drift from the code.

* Every ```python block is executed, each in a fresh namespace, in a temporary working directory, with the demo
  cache in a temporary folder shared by the blocks (the docs collect the same tiny demos, so later blocks load
  them). A block preceded by a ``<!-- no-run -->`` line is skipped (the doc says why, e.g. it needs a robot); one
  preceded by ``<!-- slow -->`` runs only with the slow tests (ManiSkill's SAPIEN takes minutes to start).
* Every ```bash block's ``python recipes/X.py ...`` (or ``torchrun ... recipes/X.py ...``) names a recipe that
  exists, and its flags parse with that recipe's own parser (``parse_config``'s tyro, or argparse); parsing stops
  there, nothing is trained. ``python scripts/X.py`` names a script that exists.
"""

from __future__ import annotations

import argparse
import re
import runpy
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NO_RUN, SLOW = "<!-- no-run -->", "<!-- slow -->"
_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.DOTALL | re.MULTILINE)


def code_blocks(language: str) -> list[tuple[str, str, str]]:
    """``(id "file:line", code, marker)`` of every fenced ``language`` block; ``marker`` is the line before it
    when that is ``NO_RUN`` or ``SLOW``, else ``""``."""
    blocks = []
    for doc in DOCS:
        text = doc.read_text()
        for match in _FENCE.finditer(text):
            if match.group(1) != language:
                continue
            line = text.count("\n", 0, match.start()) + 1
            before = text[:match.start()].rstrip("\n").rsplit("\n", 1)[-1].strip()
            marker = before if before in (NO_RUN, SLOW) else ""
            blocks.append((f"{doc.relative_to(ROOT)}:{line}", match.group(2), marker))
    return blocks


_ASSIGNMENT = re.compile(r"^([A-Za-z_]\w*)=(\S*)")
_LOOP = re.compile(r"\bfor ([A-Za-z_]\w*) in (\S+)")
_VARIABLE = re.compile(r"\$\{?([A-Za-z_]\w*)\}?")


def commands(bash: str) -> list[list[str]]:
    """The commands of a bash block as argv lists: continuation lines joined, comments dropped, and ``$NAME`` set
    from the block's ``NAME=value`` assignments and ``for NAME in first ...`` loops (their first value)."""
    variables: dict[str, str] = {}
    found = []
    for line in bash.replace("\\\n", " ").splitlines():
        line = _VARIABLE.sub(lambda m: variables.get(m.group(1), m.group(0)), line.strip())
        for loop in _LOOP.finditer(line):
            variables[loop.group(1)] = loop.group(2).rstrip(";")
        argv = shlex.split(line, comments=True)
        for word in argv:
            if not (assignment := _ASSIGNMENT.match(word)):
                break
            variables[assignment.group(1)] = assignment.group(2)
        if argv:
            found.append(argv)
    return found


def recipe_calls(bash: str) -> list[tuple[str, list[str]]]:
    """``(recipes/X.py, flags)`` for every command of ``bash`` that runs a recipe with python or torchrun (also
    behind ``nice``, ``srun`` or variable assignments)."""
    calls = []
    for argv in commands(bash):
        runner = next((i for i, word in enumerate(argv) if word in ("python", "python3", "torchrun")), None)
        if runner is None:
            continue
        for i, word in enumerate(argv[runner + 1:], start=runner + 1):
            if word.startswith("recipes/") and word.endswith(".py"):
                calls.append((word, argv[i + 1:]))
                break
    return calls


PYTHON_BLOCKS = code_blocks("python")
BASH_BLOCKS = code_blocks("bash")


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("docs_cache")


@pytest.mark.parametrize("block", [pytest.param(b, id=b[0], marks=[pytest.mark.slow] if b[2] == SLOW else [])
                                   for b in PYTHON_BLOCKS])
def test_python_block_runs(block, shared_cache, tmp_path, monkeypatch):
    where, code, marker = block
    if marker == NO_RUN:
        pytest.skip(f"{where} is marked {NO_RUN}")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RL4D_CACHE", str(shared_cache))
    monkeypatch.setenv("WANDB_MODE", "disabled")
    exec(compile(code, where, "exec"), {"__name__": "__docs__"})  # noqa: S102 (the docs' own code)


class _Parsed(BaseException):
    """Raised by the patched parsers once the flags parsed: the recipe stops before it builds or runs anything."""


def _parse_then_stop(monkeypatch) -> None:
    import tyro

    real_tyro_cli, real_parse_args = tyro.cli, argparse.ArgumentParser.parse_args

    def tyro_cli(*args, **kwargs):
        raise _Parsed(real_tyro_cli(*args, **kwargs))

    def parse_args(self, *args, **kwargs):
        raise _Parsed(real_parse_args(self, *args, **kwargs))

    monkeypatch.setattr(tyro, "cli", tyro_cli)
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_args)


def test_bash_blocks_name_recipes_and_scripts_that_exist():
    missing = []
    for where, code, _ in BASH_BLOCKS:
        for argv in commands(code):
            missing += [f"{where}: {word}" for word in argv
                        if word.startswith(("recipes/", "scripts/", "benchmarks/")) and word.endswith((".py", ".sh"))
                        and not (ROOT / word).exists()]
    assert missing == []
    assert sum(len(recipe_calls(code)) for _, code, _ in BASH_BLOCKS) > 20  # the scan finds the docs' commands


def parse_error(recipe: str, flags: list[str], monkeypatch, capsys) -> str | None:
    """None when ``recipe`` (run as ``__main__`` from the repository root) parses ``flags``, else why not."""
    _parse_then_stop(monkeypatch)
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(sys, "argv", [recipe, *flags])
    try:
        runpy.run_path(str(ROOT / recipe), run_name="__main__")
    except _Parsed:
        return None
    except SystemExit as err:
        return f"`{recipe} {shlex.join(flags)}` does not parse (exit {err.code}):\n{capsys.readouterr().err[-2000:]}"
    return f"`{recipe}` finished without parsing its flags through tyro or argparse"


@pytest.mark.parametrize("block", BASH_BLOCKS, ids=[b[0] for b in BASH_BLOCKS])
def test_bash_block_recipe_flags_parse(block, monkeypatch, capsys):
    where, code, _ = block
    calls = recipe_calls(code)
    if not calls:
        pytest.skip(f"{where} runs no recipe")
    errors = [error for recipe, flags in calls if (error := parse_error(recipe, flags, monkeypatch, capsys))]
    assert errors == [], f"{where}: " + "\n".join(errors)


def test_a_misspelt_flag_or_value_does_not_parse(monkeypatch, capsys):
    assert parse_error("recipes/dp3.py", ["--train.seed", "1"], monkeypatch, capsys) is None
    assert "does not parse" in parse_error("recipes/dp3.py", ["--train.sed", "1"], monkeypatch, capsys)
    assert "does not parse" in parse_error("recipes/results_table.py", ["runs/x", "--best-k", "3"], monkeypatch, capsys)


def test_the_block_scanner_reads_fences_markers_and_continuations(tmp_path, monkeypatch):
    doc = tmp_path / "x.md"
    doc.write_text("text\n<!-- no-run -->\n```python\nrobot.go()\n```\n```python\nx = 1\n```\n<!-- slow -->\n"
                   "```python\ny = 2\n```\n```bash\nS=1\nfor T in door hammer; do\n"
                   "  nice python recipes/dp3.py --task $T \\\n    --train.seed ${S}   # c\ndone\n```\n")
    monkeypatch.setattr(sys.modules[__name__], "DOCS", [doc])
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert [(w, m) for w, _, m in code_blocks("python")] == [("x.md:3", NO_RUN), ("x.md:6", ""), ("x.md:10", SLOW)]
    (_, bash, _), = code_blocks("bash")
    assert recipe_calls(bash) == [("recipes/dp3.py", ["--task", "door", "--train.seed", "1"])]
    assert commands(bash)[0] == ["S=1"] and commands(bash)[-1] == ["done"]
