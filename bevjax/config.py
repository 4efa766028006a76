"""Named presets of the whole bevjax configuration (ml_collections).

`get_config(preset)` returns one `ConfigDict` with the sections `model`, `data`,
`train`, `parallel`, `eval` and the top-level `seed`. Presets: `nano` (a small CNN and a
50x50 BEV that train on a CPU), and the paper's `tiny`, `small`, `base` (SPEC 1).
"""

from __future__ import annotations

import ml_collections

PRESETS = ("nano", "tiny", "small", "base")


# ---------------------------------------------------------------- model section
def _model_config(preset: str) -> ml_collections.ConfigDict:
    m = ml_collections.ConfigDict()
    m.preset = preset
    m.num_cams = 6
    m.num_classes = 10
    m.image_hw = (480, 800)
    return m


# ----------------------------------------------------------------- data section
def _data_config(preset: str) -> ml_collections.ConfigDict:
    d = ml_collections.ConfigDict()
    d.root = ""
    return d


# ---------------------------------------------------------------- train section
def _train_config(preset: str) -> ml_collections.ConfigDict:
    t = ml_collections.ConfigDict()
    t.steps = 1000
    t.batch_size = 1
    return t


def _parallel_config(preset: str) -> ml_collections.ConfigDict:
    p = ml_collections.ConfigDict()
    p.mode = "jit"
    return p


# ----------------------------------------------------------------- eval section
def _eval_config(preset: str) -> ml_collections.ConfigDict:
    e = ml_collections.ConfigDict()
    return e


def get_config(preset: str = "nano") -> ml_collections.ConfigDict:
    """The full configuration of `preset` (one of PRESETS)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {PRESETS}")
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.model = _model_config(preset)
    config.data = _data_config(preset)
    config.train = _train_config(preset)
    config.parallel = _parallel_config(preset)
    config.eval = _eval_config(preset)
    return config
