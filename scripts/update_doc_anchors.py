r"""Re-point the `file:line` anchors of a Markdown page at the definitions they name.

  python -m scripts.update_doc_anchors docs/architecture.md

An anchor is written "`name` (`bevjax/file.py:123`)": the line is rewritten to the line
of `def name` / `class name` in that file (the first, at any indentation). A name that
is no longer defined there is an error naming it, and the page is left as it was.
"""

from __future__ import annotations

import pathlib
import re
import sys

ANCHOR = re.compile(r"`(\w+)` \(`((?:bevjax|experiments|scripts)/[\w/]+\.py):(\d+)`\)")


def definition_line(root: pathlib.Path, path: str, name: str) -> int:
    """1-based line of the first `def name` / `class name` in root/path."""
    for number, line in enumerate((root / path).read_text().splitlines(), 1):
        if re.match(rf"\s*(def|class) {re.escape(name)}\b", line):
            return number
    raise LookupError(f"{path} defines no {name!r}")


def update(page: pathlib.Path, root: pathlib.Path) -> int:
    """Rewrite the anchors of `page` in place; returns how many changed."""
    text = page.read_text()
    changed = 0

    def repoint(match: re.Match) -> str:
        nonlocal changed
        name, path, line = match.groups()
        new = definition_line(root, path, name)
        changed += int(new != int(line))
        return f"`{name}` (`{path}:{new}`)"

    page.write_text(ANCHOR.sub(repoint, text))
    return changed


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    page = pathlib.Path(argv[1])
    try:
        changed = update(page, pathlib.Path.cwd())
    except LookupError as error:
        print(f"{page}: {error}", file=sys.stderr)
        return 1
    print(f"{page}: {changed} anchors re-pointed")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
