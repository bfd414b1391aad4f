"""Every `mgpp ...` command in README.md and the docs pages parses with the real CLI parser.

Each command is parsed, never run, by `mgpp.cli.build_parser()` (the parser `mgpp` itself uses), so an
unknown flag, a missing required argument, a bad value (an unknown task, a count of 0) or a wrong
subcommand fails this test, naming the file and line.

Where commands are read:
- README.md and every page under docs/ except docs/experiments.md and docs/configs/retired/. The
  experiments log is historical: each command is written as its run used it at its commit, with the
  log's shorthands (a brace list for two runs, `[a | b]` for alternatives, `--task ...` for tasks
  elided) and any option removed since, and the log is not rewritten.
- Code blocks fenced with no language or with bash/sh/shell/console/text (python blocks are skipped),
  one shell line at a time: a trailing backslash continues the line, `#` starts a comment, and `&&`,
  `||`, `;` and `|` separate commands. A command is what follows `mgpp` (or `.venv/bin/mgpp`) at the
  start of a command (after `VAR=value` words and shell words such as `time`, `do`), or `-m mgpp.cli`
  anywhere (as in `torchrun --nproc_per_node 2 -m mgpp.cli train ...`).
- Inline code that holds such a command (`mgpp eval --checkpoint ...`), also when it wraps onto the
  next line of the paragraph.

How to write a command so that it is read as meant (the convention):
- A command in a code block is meant to be run: it must be complete, its required arguments there.
  Write `...` where arguments are left out on purpose (`mgpp train ... --val-data DIR`): then every
  option given must still exist for that subcommand and take a valid value, but required ones may be
  missing.
- Inline code in prose often names a subcommand (`mgpp eval`) or shows one option (`mgpp eval --workers
  2`), so there the subcommand, every option and every value are checked, required arguments are not.
  Put a command meant to be copied in a code block. A word after `mgpp` that ends in a colon is one of
  mgpp's messages (`mgpp eval: error: ...`), not a command.
- Placeholders: a word in capitals (S, OUT, RUN, TASK, DIR2), a word with a shell variable in it ($t,
  bimanual_$t, data/${t}_train) or words in angle brackets (<the demo's folder>) stand for a value, and
  are replaced by one the argument accepts (its first choice, a task name for --task, else 1). Inside a
  path (data/T_train) a capital is text.
- `{a,b}` lists expand as bash expands them; `[--flag V]` marks an optional part and is read as
  `--flag V`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

from mgpp.cli import build_parser

ROOT = Path(__file__).resolve().parents[2]
EXCLUDED = ("docs/experiments.md", "docs/configs/retired/")  # historical commands, see the docstring
SHELL_LANGS = {"", "bash", "sh", "shell", "console", "text"}
SHELL_WORDS = {"time", "do", "then", "else", "exec", "nohup"}  # words a command may follow
SEPARATORS = {"&&", "||", ";", "|", "&"}
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*$|\$")  # a word in capitals, or any word with a shell variable
ANGLED = re.compile(r"<[A-Za-z][^<>\n]*>")
FENCE = re.compile(r"^(\s*)(```+|~~~+)\s*([\w+-]*)")


@dataclass(frozen=True)
class Command:
    source: str  # "README.md:12"
    text: str  # the command as written (continuations joined)
    args: tuple[str, ...]  # the words after `mgpp`, braces expanded, brackets stripped
    inline: bool


class CommandError(Exception):
    pass


# ---------------------------------------------------------------------------------------------- reading


def _code_blocks_and_prose(text: str) -> tuple[list[tuple[int, str, str]], list[tuple[int, str]]]:
    """Fenced blocks as (first line number, language, body) and the prose between them as
    (first line number, paragraph)."""
    blocks, prose, para, para_start = [], [], [], 0
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m:
            indent, fence, lang = len(m.group(1)), m.group(2), m.group(3).lower()
            body, start = [], i + 2
            i += 1
            while i < len(lines) and not lines[i].strip().startswith(fence):
                body.append(lines[i][indent:] if lines[i][:indent].isspace() else lines[i].lstrip())
                i += 1
            blocks.append((start, lang, "\n".join(body)))
            if para:
                prose.append((para_start, "\n".join(para)))
                para = []
        elif not lines[i].strip():
            if para:
                prose.append((para_start, "\n".join(para)))
                para = []
        else:
            if not para:
                para_start = i + 1
            para.append(lines[i])
        i += 1
    if para:
        prose.append((para_start, "\n".join(para)))
    return blocks, prose


def _code_spans(paragraph: str) -> list[tuple[int, str]]:
    """CommonMark code spans: a run of n backticks opens, the next run of exactly n closes.
    Returns (line offset in the paragraph, content with line breaks as spaces)."""
    spans, i = [], 0
    while True:
        m = re.compile(r"`+").search(paragraph, i)
        if not m:
            return spans
        ticks = m.group(0)
        close = re.compile(rf"(?<!`){ticks}(?!`)").search(paragraph, m.end())
        if not close:
            i = m.end()
            continue
        body = paragraph[m.end() : close.start()]
        spans.append((paragraph.count("\n", 0, m.start()), " ".join(body.split())))
        i = close.end()


def _expand_braces(word: str) -> list[str]:
    """bash's brace expansion of one word: pre{a,b}post -> prea post, preb post (nested too)."""
    depth, start = 0, None
    for k, ch in enumerate(word):
        if ch == "{" and (k == 0 or word[k - 1] != "$"):
            if depth == 0:
                start = k
            depth += 1
        elif ch == "}" and depth:
            depth -= 1
            if depth == 0 and start is not None:
                inner, parts, level, last = word[start + 1 : k], [], 0, 0
                for j, c in enumerate(inner):
                    level += (c == "{") - (c == "}")
                    if c == "," and level == 0:
                        parts.append(inner[last:j])
                        last = j + 1
                if not parts:  # no top-level comma: not a list, left as it is
                    start = None
                    continue
                parts.append(inner[last:])
                return [w for p in parts for w in _expand_braces(word[:start] + p + word[k + 1 :])]
    return [word]


def _commands_of_line(line: str) -> list[tuple[str, ...]]:
    """The mgpp commands of one shell line, each as its words after `mgpp`."""
    line = ANGLED.sub("ANGLED", line)  # <words in angle brackets>: a placeholder
    lexer = shlex.shlex(line, posix=True, punctuation_chars=";&|")
    lexer.whitespace_split, lexer.commenters = True, "#"
    words = list(lexer)
    found, current = [], []
    for w in [*words, ";"]:
        if w not in SEPARATORS:
            current.append(w)
            continue
        simple, current = current, []
        if "mgpp.cli" in simple:
            k = simple.index("mgpp.cli")
            if k and simple[k - 1] == "-m":
                found.append(tuple(simple[k + 1 :]))
            continue
        k = 0
        while k < len(simple) and (re.match(r"^\w+=", simple[k]) or simple[k] in SHELL_WORDS):
            k += 1
        if k < len(simple) and (simple[k] == "mgpp" or simple[k].endswith("/mgpp")):
            if k + 1 < len(simple) and simple[k + 1].endswith(":"):  # `mgpp eval: error: ...`, a message
                continue
            found.append(tuple(simple[k + 1 :]))
    return found


def _normalize(args: tuple[str, ...]) -> tuple[str, ...]:
    out = []
    for w in args:
        w = w[1:] if w.startswith("[") else w
        w = w[:-1] if w.endswith("]") and "[" not in w else w
        out.extend(_expand_braces(w))
    return tuple(w for w in out if w)


def commands_in_markdown(text: str, name: str) -> list[Command]:
    """Every mgpp command of a markdown text, in code blocks and inline code."""
    blocks, prose = _code_blocks_and_prose(text)
    found: list[Command] = []
    for start, lang, body in blocks:
        if lang not in SHELL_LANGS:
            continue
        logical, first = "", None
        for k, raw in enumerate([*body.splitlines(), ""]):
            first = start + k if first is None else first
            if raw.rstrip().endswith("\\"):
                logical += raw.rstrip()[:-1] + " "
                continue
            logical += raw
            found += [
                Command(f"{name}:{first}", " ".join(logical.split()), _normalize(a), inline=False)
                for a in _commands_of_line(logical)
            ]
            logical, first = "", None
    for start, para in prose:
        for offset, span in _code_spans(para):
            if not re.search(r"(^|[\s/])mgpp(\.cli)?\s", span):
                continue
            try:
                cmds = _commands_of_line(span)
            except ValueError as e:  # unbalanced quotes: a broken command
                cmds = [("<unparsable>", str(e))]
            found += [Command(f"{name}:{start + offset}", span, _normalize(a), inline=True) for a in cmds]
    return found


def doc_files() -> list[Path]:
    files = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [f for f in files if not str(f.relative_to(ROOT)).startswith(EXCLUDED)]


def all_commands() -> list[Command]:
    return [c for f in doc_files() for c in commands_in_markdown(f.read_text(), str(f.relative_to(ROOT)))]


# ---------------------------------------------------------------------------------------------- parsing


def _raising(parser: argparse.ArgumentParser) -> None:
    def error(message: str):
        raise CommandError(f"{parser.prog}: {message}")

    parser.error = error  # type: ignore[method-assign]


def _value_for(action: argparse.Action | None) -> str:
    """A value the argument accepts, for a placeholder."""
    if action is None:
        return "1"
    for v in [*(map(str, action.choices or ())), "1", "bimanual_lift_tray", "bimanual_lift_tray=1", "x"]:
        try:
            converted = action.type(v) if action.type else v
        except (argparse.ArgumentTypeError, TypeError, ValueError):
            continue
        if not action.choices or converted in action.choices:
            return v
    return "1"


def _fill_placeholders(sub: argparse.ArgumentParser, words: list[str]) -> list[str]:
    options = sub._option_string_actions
    positionals = [a for a in sub._actions if not a.option_strings]
    pos_i, current, taken, out = 0, None, 0, []
    for w in words:
        if w.startswith("-") and w.split("=")[0] in options:
            action = options[w.split("=")[0]]
            current = action if action.nargs != 0 and "=" not in w else None
            taken = 0
            out.append(w)
            continue
        if current is None:  # a positional argument
            action = positionals[min(pos_i, len(positionals) - 1)] if positionals else None
            if action is not None and action.nargs not in ("+", "*"):
                pos_i += 1
        else:
            action = current
            taken += 1
            if current.nargs in (None, 1) or (isinstance(current.nargs, int) and taken >= current.nargs):
                current = None
        out.append(_value_for(action) if PLACEHOLDER.search(w) else w)
    return out


def check(command: Command) -> None:
    """Parse the command with mgpp's parser; raise CommandError naming what is wrong."""
    words = list(command.args)
    if words[:1] == ["<unparsable>"]:
        raise CommandError(f"not a shell command: {words[1]}")
    parser = build_parser()
    _raising(parser)
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    for sub in subs.values():
        _raising(sub)
    if not words:
        raise CommandError("no subcommand")
    if words[0] not in subs:
        raise CommandError(f"unknown subcommand {words[0]!r} (mgpp has {', '.join(subs)})")
    sub = subs[words[0]]
    fragment = command.inline or "..." in words
    words = [w for w in words if w != "..."]
    if fragment:
        for action in sub._actions:
            action.required = False
    words = [words[0], *_fill_placeholders(sub, words[1:])]
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            parser.parse_args(words)
        except SystemExit as e:  # --help / --version print and exit 0
            if e.code not in (0, None):
                raise CommandError(f"exited {e.code}") from None


def failures(commands: list[Command]) -> list[str]:
    out = []
    for c in commands:
        try:
            check(c)
        except CommandError as e:
            out.append(f"{c.source}: `{c.text}`\n    -> {e}")
    return out


# ------------------------------------------------------------------------------------------------ tests


def test_every_command_in_the_readme_and_the_docs_parses():
    commands = all_commands()
    bad = failures(commands)
    assert not bad, f"{len(bad)} of {len(commands)} commands do not parse:\n" + "\n".join(bad)


def test_the_docs_hold_commands_and_both_kinds_are_read():
    commands = all_commands()
    by_file = {c.source.split(":")[0] for c in commands}
    assert len(commands) >= 100, len(commands)  # a reader that found nothing would pass the test above
    assert "README.md" in by_file and any(c.inline for c in commands) and any(not c.inline for c in commands)
    assert not any(s.startswith(EXCLUDED) for s in by_file)


PLANTED = """
Some prose with `mgpp tasks` and a block:

```
mgpp collect --task bimanual_lift_tray --episodes 5 --out data/x
mgpp eval --checkpoint checkpoints/lift_tray_mgpp --task bimanual_lift_tray --out evals/x --bogus-flag
```
"""


def test_a_planted_unknown_flag_fails():
    commands = commands_in_markdown(PLANTED, "planted.md")
    assert [c.args[0] for c in commands] == ["collect", "eval", "tasks"]  # `mgpp tasks` inline, too
    bad = failures(commands)
    assert len(bad) == 1 and "planted.md:6" in bad[0] and "--bogus-flag" in bad[0], bad


@pytest.mark.parametrize(
    ("markdown", "says"),
    [
        ("`mgpp eval --checkpoint C --task bimanual_lift_tray --bogus-flag 3 --out O`", "--bogus-flag"),
        ("```\nmgpp eval --checkpoint C --task bimanual_lift_tray\n```", "--out"),  # missing required
        ("`mgpp collect --replay-from`", "expected one argument"),  # an option without its value
        ("```bash\nmgpp evaluate --checkpoint C\n```", "evaluate"),  # wrong subcommand
        ("`mgpp collect --task lift_the_tray --episodes 5 --out D`", "lift_the_tray"),  # unknown task
        ("`mgpp collect --task bimanual_lift_tray --episodes 0 --out D`", "must be >= 1"),
        ("`mgpp train ... --no-such-option`", "--no-such-option"),  # a fragment still checks options
        ("`mgpp dataset inspekt`", "inspekt"),
        ("```\nmgpp eval --checkpoint C --task bimanual_lift_tray \\\n  --out O --workers \\\n  x\n```", "x"),
    ],
)
def test_what_fails(markdown, says):
    (command,) = commands_in_markdown(markdown, "t.md")
    bad = failures([command])
    assert len(bad) == 1 and says in bad[0].split("->")[1], bad


@pytest.mark.parametrize(
    "markdown",
    [
        "`mgpp eval`, `mgpp dataset validate` and `mgpp quickstart --help` are mentions or complete",
        "`mgpp train ... --val-data DIR --val-every 250`",  # a fragment
        "`mgpp eval --workers 2` against `--workers 1`",  # inline: options only
        "`mgpp train --data <the demo's 50 demos> --steps 300 --workers W`",
        "`mgpp eval --checkpoint RUN --task T --episodes N --start-seed S --split test --out OUT`",
        "```\nfor t in a b; do mgpp collect --task $t --episodes 2 --out data/$t; done  # a loop\n```",
        "```\nmgpp train --data data/{lift_tray,push_box}_train --out runs/x --steps 10 \\\n  --no-augment\n```",
        "```\ntorchrun --nproc_per_node 2 -m mgpp.cli train --data data/x --out runs/ddp --device cpu\n```",
        "```\nmgpp collect --task bimanual_lift_tray --episodes 100 --out d [--seed 0] [--workers 2]\n```",
        "`mgpp table docs/evals/test_split/multitask_mgpp --out docs/results.md --title 'A title'`",
        "`mgpp curves runs/a runs/b --out\ndocs/curves.png` wraps onto the next line",
    ],
)
def test_what_passes(markdown):
    commands = commands_in_markdown(markdown, "t.md")
    assert commands and not failures(commands), failures(commands)


def test_a_message_of_mgpp_is_not_a_command():
    assert not commands_in_markdown("`mgpp eval: error: no such checkpoint` is what it says", "t.md")


def test_brace_lists_expand_as_bash_does():
    assert _expand_braces("data/{a,b}_train") == ["data/a_train", "data/b_train"]
    assert _expand_braces("{x,y{1,2}}z") == ["xz", "y1z", "y2z"]
    assert _expand_braces("${T}/{only}") == ["${T}/{only}"]  # a variable and a one-item brace stay
    (c,) = commands_in_markdown("```\nmgpp replay --data data/{a,b} --out o\n```", "t.md")
    assert c.args == ("replay", "--data", "data/a", "data/b", "--out", "o")
