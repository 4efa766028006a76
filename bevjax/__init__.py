"""bevjax: BEVFormer in pure JAX / Flax.

The public API, imported lazily so that host-side code (`bevjax.data`, `bevjax.eval`)
never pulls in JAX just by importing the package:

    from bevjax import get_config, init_params, init_state, make_predict_fn
    config = get_config("nano")
    variables = init_params(config, jax.random.key(0))
    state = init_state(config, batch_size=1)
    predict = make_predict_fn(config)
    detections, state = predict(variables, state, frame)

Also `frame_step`, `encode_clip`, `BEVState`, `param_labels` (bevjax.model) and
`decode_detections` (bevjax.nn.heads).
"""

import importlib

_EXPORTS = {
    "get_config": "bevjax.config",
    "init_params": "bevjax.predict",
    "init_state": "bevjax.predict",
    "make_predict_fn": "bevjax.predict",
    "validate_frame": "bevjax.predict",
    "BEVState": "bevjax.model",
    "frame_step": "bevjax.model",
    "encode_clip": "bevjax.model",
    "param_labels": "bevjax.model",
    "build_model": "bevjax.model",
    "decode_detections": "bevjax.nn.heads",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'bevjax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
