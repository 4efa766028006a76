r"""Compare bevjax with a dump of the official BEVFormer code, stage by stage.

  bash ../shared/reference/setup.sh
  /tmp/official-ref-venv/bin/python ../shared/reference/make_ref.py --bev 50 \
      --motion-seed 3 --out /tmp/ref-tiny                         # full-size tiny, 66b65f3
  python -m scripts.check_reference --dump /tmp/ref-tiny [--markdown FILE]

Imports the dump's official_ckpt.pth (the import must be one to one), runs every stage
through `bevjax.convert.reference_head` / `reference_image_features` and prints one row
per quantity: max |bevjax - official float32|, max |bevjax - official float64| and the
tolerance derived from the dump's float64 floor (`bevjax.convert.parity`). Exits 1 when a
row fails. The release (66b65f3 or 68e6af5's legacy shift) comes from the dump's meta.
"""

from __future__ import annotations

import sys
import time

from absl import app, flags

_DUMP = flags.DEFINE_string("dump", None, "A make_ref.py output directory.")
_ARRAYS = flags.DEFINE_string("arrays", "official_ref.npz", "The dump's array file.")
_BASE = flags.DEFINE_string(
    "base", None, "For a subset dump: the dump whose weights and inputs it shares."
)
_MARKDOWN = flags.DEFINE_string("markdown", None, "Also write the table to this file.")


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if not _DUMP.value:
        raise app.UsageError("--dump is required")
    from bevjax.convert import parity

    start = time.perf_counter()
    dump = parity.load_dump(_DUMP.value, _ARRAYS.value, base=_BASE.value)
    rows = parity.compare_dump(dump)
    meta = dump.meta
    header = (
        f"official BEVFormer {meta.get('commit', '?')[:7]} (legacy_shift="
        f"{meta.get('legacy_shift')}), bev {meta['arch']['bev']}, {meta['arch']['num_query']} "
        f"queries, {meta['arch']['embed_dims']} dims: {sum(r.ok for r in rows)} / {len(rows)} "
        f"rows within tolerance ({time.perf_counter() - start:.0f} s)"
    )
    table = parity.format_rows(rows)
    print(header + "\n\n" + table)
    if _MARKDOWN.value:
        with open(_MARKDOWN.value, "w") as f:
            f.write(header + "\n\n" + table + "\n")
    sys.exit(0 if all(r.ok for r in rows) else 1)


if __name__ == "__main__":
    app.run(main)
