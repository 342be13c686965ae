"""Write docs/cli.md, the reference of every ``poclab`` command and flag, from the command line's own parsers.

    python tools/cli_docs.py            # rewrite docs/cli.md
    python tools/cli_docs.py --check    # exit 1 when docs/cli.md is not what the parsers say (a test runs this)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from poclab.cli import build_parser

OUT = Path(__file__).resolve().parent.parent / "docs" / "cli.md"
HEADER = """# Command line reference

Every `poclab` command and its flags, generated from the parsers by `python tools/cli_docs.py` (a test checks that
this page is current). `poclab COMMAND --help` prints the same, with examples. Bad input gets one line
`poclab: error: ...` and exit status 2; see the [README](../README.md) for the core workflow and
[training.md](training.md) for training runs.
"""


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _summary(parser: argparse.ArgumentParser) -> str:
    description = (parser.description or "").strip().split("\n\n")[0]
    return " ".join(description.split())


def _flag_rows(parser: argparse.ArgumentParser) -> list[str]:
    rows = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction, argparse._VersionAction)):
            continue
        names = ", ".join(f"`{o}`" for o in action.option_strings) or f"`{action.dest.upper()}`"
        if action.option_strings and action.nargs != 0:
            names += f" {action.metavar or action.dest.upper()}"
        if action.choices and not isinstance(action.choices, dict):
            names += " (" + " \\| ".join(str(c) for c in action.choices) + ")"
        text = " ".join((action.help or "").split()).replace("|", "\\|")
        rows.append(f"| {names} | {text} |")
    return rows


def render() -> str:
    parser = build_parser()
    lines = [HEADER]
    for name, command in _subparsers(parser).items():
        children = _subparsers(command)
        for label, sub in ([(f"{name} {child}", p) for child, p in children.items()] if children
                           else [(name, command)]):
            lines += ["", f"## poclab {label}", ""]
            summary = _summary(sub) or _summary(command)
            if summary:
                lines += [summary, ""]
            rows = _flag_rows(sub)
            lines += ["| argument | meaning |", "| --- | --- |", *rows] if rows else ["No arguments."]
    return "\n".join(lines).rstrip() + "\n"


def main() -> int:
    args = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    args.add_argument("--check", action="store_true", help="only check that docs/cli.md is current")
    check = args.parse_args().check
    text = render()
    if check:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT} is out of date; run python tools/cli_docs.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
