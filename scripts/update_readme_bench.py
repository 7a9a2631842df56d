"""Replace the README's benchmark section with ``benchmarks/results/latest.md``, verbatim.

    python scripts/update_readme_bench.py [--readme README.md] [--results benchmarks/results]

The section is everything between the ``<!-- bench:start -->`` and ``<!-- bench:end -->``
lines; it becomes the command that produced the results (from ``latest.json``) and
``latest.md`` as written by the benchmark. Numbers are never edited by hand.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

START = "<!-- bench:start -->"
END = "<!-- bench:end -->"
ROOT = Path(__file__).resolve().parent.parent


class MarkerError(ValueError):
    """The README lacks the benchmark markers, or has them out of order or repeated."""


def bench_section(latest_md: str, command: str) -> str:
    """The text that goes between the markers."""
    return f"Produced by `{command}`; `python scripts/update_readme_bench.py` copied it here.\n\n{latest_md.rstrip()}\n"


def replace_section(readme: str, section: str) -> str:
    """``readme`` with the text between the markers replaced by ``section``.

    Raises:
        MarkerError: Either marker is missing or repeated, or the end comes before the start.
    """
    counts = {m: readme.count(m) for m in (START, END)}
    if counts[START] != 1 or counts[END] != 1:
        raise MarkerError(f"expected exactly one {START!r} and one {END!r} line in the README, found "
                          f"{counts[START]} and {counts[END]}")
    head, rest = readme.split(START, 1)
    if END not in rest:
        raise MarkerError(f"{END!r} comes before {START!r} in the README")
    _, tail = rest.split(END, 1)
    return f"{head}{START}\n{section.rstrip()}\n{END}{tail}"


def update(readme_path: Path, results: Path) -> bool:
    """Rewrite ``readme_path`` from ``results/latest.md`` and ``latest.json``; True when it changed."""
    latest_md = (results / "latest.md").read_text()
    command = json.loads((results / "latest.json").read_text()).get("command", "make bench")
    old = readme_path.read_text()
    new = replace_section(old, bench_section(latest_md, command))
    if new != old:
        readme_path.write_text(new)
    return new != old


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    try:
        changed = update(args.readme, args.results)
    except (MarkerError, OSError, json.JSONDecodeError) as e:
        print(f"update_readme_bench: {args.readme}: {e}", file=sys.stderr)
        return 1
    print(f"{args.readme}: benchmark section {'updated' if changed else 'already up to date'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
