"""docs/architecture.md: every `file:line` anchor points at the definition it names."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
# `name` (`bevjax/file.py:123`): the anchor of the name just before it.
ANCHOR = re.compile(r"`(\w+)` \(`((?:bevjax|experiments|scripts)/[\w/]+\.py):(\d+)`\)")


def test_architecture_anchors_point_at_their_definitions():
    text = (ROOT / "docs" / "architecture.md").read_text()
    anchors = ANCHOR.findall(text)
    assert len(anchors) >= 30
    assert len(anchors) == len(re.findall(r"\.py:\d+`", text)), "an anchor without its name"
    for name, path, line in anchors:
        lines = (ROOT / path).read_text().splitlines()
        assert int(line) <= len(lines), f"{path}:{line} is past the end"
        definition = lines[int(line) - 1]
        assert re.match(rf"\s*(def|class) {name}\b", definition), (
            f"docs/architecture.md: {path}:{line} should define {name!r}, it reads "
            f"{definition.strip()!r} (python -m scripts.update_doc_anchors docs/architecture.md)"
        )
