"""Flax modules of BEVFormer: backbone, neck, attention, encoder, heads.

Every module takes keyword-only fields. A field that comes from `config.model` has the
config key's name in every module that uses it (`embed_dims`, `fpn_levels`, `sca`,
`num_encoder_layers`, ...), so a parent builds a child from its own fields with
`shared_fields(Child, self)` and `bevjax.model.build_model` builds the whole model from
`config.model` the same way: one mapping, no copied lists of fields.
"""

from __future__ import annotations

import dataclasses
from typing import Any

_FLAX_FIELDS = ("parent", "name")


def module_fields(module_cls: type) -> tuple[str, ...]:
    """The configurable fields of a Flax module class (not Flax's parent / name)."""
    return tuple(f.name for f in dataclasses.fields(module_cls) if f.name not in _FLAX_FIELDS)


def shared_fields(module_cls: type, source: Any) -> dict[str, Any]:
    """{field: value} for each field of `module_cls` that `source` (a module instance,
    or a mapping such as `config.model`) has under the same name."""
    if hasattr(source, "keys"):
        return {name: source[name] for name in module_fields(module_cls) if name in source}
    return {
        name: getattr(source, name) for name in module_fields(module_cls) if hasattr(source, name)
    }
