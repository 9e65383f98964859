"""Regenerate the result tables of README.md from the scenarios (one command, no hand edits).

Each table sits between a pair of markers in README.md::

    <!-- results:NAME begin: pmrac-mav compare ARGS... -->
    ...rows written by this script...
    <!-- results:NAME end -->

The ``begin`` marker carries the ``pmrac-mav compare`` arguments that produce the table
(``--markdown`` is added; several scenario files may follow each other and are flown one
after the other, rows concatenated), so the README states its own reproduction command.

    python scripts/readme_results.py            # rewrite README.md in place
    python scripts/readme_results.py --check    # exit 1 if README.md differs (nothing written)
    python scripts/readme_results.py --only edge
"""
from __future__ import annotations

import argparse
import contextlib
import io
import re
import shlex
import sys
from pathlib import Path

from pmrac_mav.cli import main as cli_main

BLOCK = re.compile(r"(<!-- results:(?P<name>[\w-]+) begin: pmrac-mav compare (?P<args>[^>]*?) -->\n)"
                   r"(?P<body>.*?)"
                   r"(<!-- results:(?P=name) end -->)", re.S)

THESIS_HEAD = ("| scenario | controller | peak (m) | RMS (m) | settle (s) | λ̂ (10 s mean) "
               "| max \\|λ̂−λ\\| from 5 s after the last event | θ̂_d,pos (10 s mean, N) "
               "| motor saturation | crashed |\n|---|---|---|---|---|---|---|---|---|---|")


def _compare(argv: list[str]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        rc = cli_main(["compare", *argv, "--markdown"])
    if rc != 0:
        raise SystemExit(f"readme_results: pmrac-mav compare {' '.join(argv)} exited {rc}")
    return out.getvalue().strip()


def table(args: str) -> str:
    """The rows for one block: a directory gives the suite table (with its header); files the
    thesis-style rows, one scenario after the other, under one header."""
    words = shlex.split(args)
    paths = [w for w in words if not w.startswith("-")]
    opts = [w for w in words if w.startswith("-")]
    if len(paths) == 1 and Path(paths[0]).is_dir():
        return _compare([paths[0], *opts])
    return "\n".join([THESIS_HEAD] + [_compare([p, *opts]) for p in paths])


def render(text: str, only: set[str] | None, say=print) -> str:
    def sub(m: re.Match) -> str:
        if only and m["name"] not in only:
            return m[0]
        say(f"readme_results: {m['name']}: pmrac-mav compare {m['args']}")
        return m[1] + table(m["args"]) + "\n" + m[5]
    return BLOCK.sub(sub, text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--readme", default="README.md")
    p.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    p.add_argument("--only", action="append", help="regenerate only this block (repeatable)")
    a = p.parse_args(argv)
    path = Path(a.readme)
    text = path.read_text()
    names = [m["name"] for m in BLOCK.finditer(text)]
    if not names:
        print(f"readme_results: no result blocks in {path}", file=sys.stderr)
        return 2
    new = render(text, set(a.only) if a.only else None, say=lambda s: print(s, file=sys.stderr))
    if a.check:
        if new != text:
            print(f"readme_results: {path} is out of date", file=sys.stderr)
            return 1
        return 0
    if new != text:
        path.write_text(new)
        print(f"readme_results: {path} rewritten ({', '.join(names)})", file=sys.stderr)
    else:
        print(f"readme_results: {path} up to date", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
