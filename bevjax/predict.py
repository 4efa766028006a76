"""The importable inference API: parameters, state and a jitted streaming predict.

    variables = init_params(config, jax.random.key(0))
    state = init_state(config, batch_size=1)
    predict = make_predict_fn(config)
    for frame in frames:                      # batched [B, ...] frame dicts (DESIGN.md)
        detections, state = predict(variables, state, frame)

`predict` checks the frame's keys, shapes and dtypes before tracing (also the per-example
shapes when it runs under `jax.vmap` or inside a caller's `lax.scan`) and raises a
ValueError / KeyError that names the key and the expected shape. `model_inputs(batch)`
picks the model's keys of a loader batch in device dtypes; `predict_mcap` runs a whole
MCAP log and writes the detections as one.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from bevjax import model as model_lib
from bevjax.model import FRAME_KEYS, BEVState
from bevjax.nn.heads import decode_detections

Detections = dict[str, jax.Array]


def _dummy_inputs(config: ml_collections.ConfigDict, batch_size: int = 1):
    m = config.model
    height, width = m.image_hw
    num_query = m.bev_hw[0] * m.bev_hw[1]
    return (
        jnp.zeros((batch_size, m.num_cams, height, width, 3), jnp.uint8),
        jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), (batch_size, m.num_cams, 4, 4)),
        jnp.zeros((batch_size, 18), jnp.float32),
        jnp.zeros((batch_size, num_query, m.embed_dims), jnp.float32),
        jnp.zeros((batch_size,), bool),
    )


def init_params(config: ml_collections.ConfigDict, rng: jax.Array | int) -> dict[str, Any]:
    """Fresh variables {'params': ..., 'batch_stats': ...} of `config.model`.

    Cheap to inspect without allocating: `jax.eval_shape(lambda r: init_params(config, r),
    jax.random.key(0))`.
    """
    if isinstance(rng, int):
        rng = jax.random.key(rng)
    model = model_lib.build_model(config)

    def init(key):
        # Draw the initial values with XLA's RngBitGenerator seeded from `key`: compiling
        # threefry for every parameter shape costs ~3x the model's own compile on CPU.
        # Deterministic for a given key on a given backend.
        seed = jax.random.bits(key, (4,), jnp.uint32)
        fast_key = jax.random.wrap_key_data(seed, impl="rbg")
        return model.init({"params": fast_key}, *_dummy_inputs(config), train=False)

    return jax.jit(init)(rng)


def init_state(config: ml_collections.ConfigDict, batch_size: int) -> BEVState:
    """An empty history state (valid False) for `batch_size` streams."""
    return model_lib.init_state(config, batch_size)


def _expected_shapes(config: ml_collections.ConfigDict, batch: int) -> dict[str, tuple]:
    m = config.model
    height, width = m.image_hw
    n = m.num_cams
    return {
        "images": (batch, n, height, width, 3),
        "lidar2img": (batch, n, 4, 4),
        "bev2global": (batch, 4, 4),
        "can_bus": (batch, 18),
        "timestamp": (batch,),
        "scene_id": (batch,),
    }


def _dtype_kind_ok(key: str, dtype: np.dtype) -> bool:
    if key == "images":
        return dtype == np.uint8
    if key == "scene_id":
        return np.issubdtype(dtype, np.integer)
    return np.issubdtype(dtype, np.floating)  # timestamp too: seconds, not integer ticks


def validate_frame(frame: dict[str, Any], config: ml_collections.ConfigDict) -> dict[str, Any]:
    """Check a batched frame against the contract; returns only the keys the model reads.

    Raises KeyError for a missing key and ValueError naming the key, the expected shape
    (images [B, N, H, W, 3] uint8 with (N, H, W) from the config, etc.) and what came in.
    """
    if not isinstance(frame, dict):
        raise ValueError(f"frame must be a dict of arrays, got {type(frame).__name__}")
    missing = [k for k in FRAME_KEYS if k not in frame]
    if missing:
        raise KeyError(f"frame is missing keys {missing}; a frame needs {list(FRAME_KEYS)}")
    images_shape = np.shape(frame["images"])
    if len(images_shape) != 5:
        raise ValueError(
            f"frame['images'] must be batched [B, N, H, W, 3] uint8, got shape {images_shape}"
        )
    batch = images_shape[0]
    if batch == 0:
        raise ValueError("frame['images'] holds a batch of 0 examples: predict needs at least 1")
    expected = _expected_shapes(config, batch)
    for key in FRAME_KEYS:
        shape = tuple(np.shape(frame[key]))
        if shape != expected[key]:
            raise ValueError(
                f"frame[{key!r}] must have shape {list(expected[key])} (B={batch}), got "
                f"{list(shape)}"
            )
        dtype = np.dtype(jnp.result_type(frame[key]))
        if not _dtype_kind_ok(key, dtype):
            want = {"images": "uint8", "scene_id": "an integer dtype"}.get(key, "a float dtype")
            raise ValueError(f"frame[{key!r}] must be {want}, got {dtype}")
    _check_values(frame, batch)
    return {k: frame[k] for k in FRAME_KEYS}


MAX_TIMESTAMP_S = 1e6  # seconds since a stream's start that float32 still resolves


def _check_values(frame: dict[str, Any], batch: int) -> None:
    """Values a model would run on without a word but whose result would be wrong: a
    non-finite pose, CAN bus, timestamp or camera matrix (NaN in the history state would
    blank every later frame of the scene), a timestamp or scene id that 32 bits cannot
    hold, and a camera whose lidar2img cannot project (zero intrinsics: its 3x3 block is
    singular). Concrete arrays only (under tracing the values are unknown)."""
    for key in ("lidar2img", "bev2global", "can_bus", "timestamp"):
        try:
            values = np.asarray(frame[key], np.float64).reshape(batch, -1)
        except jax.errors.TracerArrayConversionError:
            return
        bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1))
        if bad.size:
            raise ValueError(f"frame[{key!r}] has non-finite values in example(s) {bad.tolist()}")
    # The device keeps time and scene ids in 32 bits: float32 seconds resolve 1e6 s to
    # 0.06 s (unix seconds to 128 s), and a scene id beyond int32 would wrap.
    timestamp = np.asarray(frame["timestamp"], np.float64)
    if np.any(np.abs(timestamp) > MAX_TIMESTAMP_S):
        raise ValueError(
            f"frame['timestamp'] = {float(np.max(np.abs(timestamp))):.6g} s: give seconds since "
            f"the start of the stream (|t| <= {MAX_TIMESTAMP_S:g}), not absolute or unix time"
        )
    scene_id = np.asarray(frame["scene_id"])
    info = np.iinfo(np.int32)
    if np.any((scene_id < info.min) | (scene_id > info.max)):
        raise ValueError(
            f"frame['scene_id'] must fit in int32, got {scene_id.reshape(-1).tolist()}"
        )
    lidar2img = np.asarray(frame["lidar2img"], np.float64)
    scale = np.maximum(np.abs(lidar2img[..., :3, :3]).max(axis=(-2, -1)), 1e-30)
    singular = np.abs(np.linalg.det(lidar2img[..., :3, :3] / scale[..., None, None])) < 1e-12
    if singular.any():
        example, camera = (int(i) for i in np.argwhere(singular)[0])
        raise ValueError(
            f"frame['lidar2img'][{example}, {camera}] cannot project (its 3x3 block is "
            "singular: zero intrinsics?)"
        )


def validate_state(state: BEVState, config: ml_collections.ConfigDict, batch: int) -> None:
    if not isinstance(state, BEVState):
        raise ValueError(f"state must be a BEVState (see init_state), got {type(state).__name__}")
    m = config.model
    expected = {
        "bev": (batch, m.bev_hw[0] * m.bev_hw[1], m.embed_dims),
        "bev2global": (batch, 4, 4),
        "scene_id": (batch,),
        "timestamp": (batch,),
        "valid": (batch,),
        "can_bus_prev": (batch, 4),
    }
    for name, shape in expected.items():
        got = tuple(np.shape(getattr(state, name)))
        if got != shape:
            raise ValueError(
                f"state.{name} must have shape {list(shape)} for a batch of {batch}, got "
                f"{list(got)} (make it with init_state(config, batch_size))"
            )


# The jitted frame step of each recent config (`_jitted_predict`), oldest first.
_PREDICT_CACHE: collections.OrderedDict[str, Callable] = collections.OrderedDict()
_PREDICT_CACHE_SIZE = 8


def _jitted_predict(config: ml_collections.ConfigDict) -> Callable:
    """One `jax.jit` of the frame step + decoding per config: equal configs (by their
    JSON) share it, so evaluating one model several times (controls, probes, a final eval
    then a re-evaluation) traces and compiles it once per input shape. The function
    closes over a copy of the config, so mutating the caller's afterwards changes nothing."""
    key = config.to_json_best_effort(sort_keys=True)
    if key in _PREDICT_CACHE:
        _PREDICT_CACHE.move_to_end(key)
        return _PREDICT_CACHE[key]
    config = config.copy_and_resolve_references()
    m = config.model

    def predict_jit(variables, state, frame):
        outputs, new_state = model_lib.frame_step(
            variables, state, frame, config=config, train=False
        )
        detections = decode_detections(
            outputs["cls_logits"][-1],
            outputs["box_code"][-1],
            int(m.max_detections),
            tuple(m.post_center_range),
            float(m.get("heading_from_motion_mps", 0.0)),
        )
        if "seg_logits" in outputs:  # the map segmentation head: last layer's masks
            height, width = m.bev_hw
            logits = outputs["seg_logits"][-1]
            detections["seg"] = jax.nn.sigmoid(logits).reshape(*logits.shape[:2], height, width)
        return detections, new_state

    _PREDICT_CACHE[key] = jitted = jax.jit(predict_jit)
    while len(_PREDICT_CACHE) > _PREDICT_CACHE_SIZE:
        _PREDICT_CACHE.popitem(last=False)
    return jitted


def make_predict_fn(
    config: ml_collections.ConfigDict,
) -> Callable[[dict[str, Any], BEVState, dict[str, Any]], tuple[Detections, BEVState]]:
    """A streaming `predict(variables, state, frame) -> (detections, state')`.

    detections: boxes [B, K, 9] (x, y, z, w, l, h, yaw, vx, vy in the BEV frame), scores
    [B, K], labels [B, K] int32, valid [B, K] bool, K = config.model.max_detections; with
    `config.model.seg_head` also seg [B, S, H, W] float32, the BEV map probabilities
    (`bevjax.constants.SEG_CLASSES`; row = y, column = x of the BEV frame). Predict
    functions of equal configs share one compiled step.
    """
    jitted = _jitted_predict(config)

    def predict(
        variables: dict[str, Any], state: BEVState, frame: dict[str, Any]
    ) -> tuple[Detections, BEVState]:
        frame = validate_frame(frame, config)
        validate_state(state, config, np.shape(frame["images"])[0])
        return jitted(variables, state, frame)

    return predict


def model_inputs(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The model's keys (`FRAME_KEYS`) of a host batch [B, ...] in device dtypes
    (`bevjax.data.loader.device_arrays`: float64 narrowed to float32); the rest (GT,
    sample tokens) is left out."""
    from bevjax.data import loader

    missing = [k for k in FRAME_KEYS if k not in batch]
    if missing:
        raise KeyError(f"frame batch lacks {missing} (the model reads {list(FRAME_KEYS)})")
    return loader.device_arrays({k: batch[k] for k in FRAME_KEYS})


# ------------------------------------------------------------------------------ MCAP
def predict_mcap(
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    input_path: str,
    output_path: str,
    *,
    copy_input: bool = True,
    score_threshold: float = 0.2,
) -> dict[str, float]:
    """Detections of every keyframe of the MCAP log `input_path` (read by
    `bevjax.data.mcap_io.McapSource`, resized / padded as in training, the history
    carried frame to frame) written to `output_path` as foxglove.SceneUpdate on
    /bevformer/detections at each keyframe's log time; with `copy_input` the input
    streams too, so an MCAP viewer shows the detections over the cameras.

    The output is written to `OUTPUT.partial` and renamed when complete: a failure
    leaves no partial file that looks like a result, and an output path that is the
    input itself is refused before anything is opened for writing.

    Returns {'frames', 'boxes', 'seconds_per_frame'} (latency of predict after the
    first, compiling, frame).
    """
    import os

    from bevjax.data.mcap_io import McapDetectionWriter, McapSource

    if os.path.exists(output_path) and os.path.samefile(input_path, output_path):
        raise ValueError(
            f"predict_mcap: the output {output_path} is the input log: write the detections "
            "to another file (the input would be overwritten)"
        )
    bev_frame = "ego" if config.data.bev_frame == "ego" else "lidar"
    source = McapSource(input_path, bev_frame=bev_frame)
    if len(source) == 0:
        raise ValueError(f"{input_path}: no complete keyframes")
    partial = f"{output_path}.partial"
    try:
        with McapDetectionWriter(partial, copy_from=input_path if copy_input else None) as writer:
            boxes_written, latencies = _predict_into(
                writer, source, config, variables, score_threshold
            )
        os.replace(partial, output_path)
    finally:
        if os.path.exists(partial):
            os.remove(partial)
    steady = latencies[1:] or latencies
    return {
        "frames": len(source),
        "boxes": boxes_written,
        "seconds_per_frame": float(np.mean(steady)),
    }


def _predict_into(writer, source, config, variables, score_threshold) -> tuple[int, list]:
    """Every keyframe of `source` through `predict` (the state carried); the detections
    with at least `score_threshold` written to `writer`. Returns (boxes written,
    latency of each frame in seconds)."""
    import time

    from bevjax.data import loader

    predict = make_predict_fn(config)
    state = init_state(config, 1)
    no_augmentation = {"scale": 1.0, "flip": False}
    boxes_written, latencies = 0, []
    for index in range(len(source)):
        frame = loader.prepare_frame(source[index], config.data, no_augmentation)
        inputs = model_inputs({k: np.asarray(frame[k])[None] for k in FRAME_KEYS})
        start = time.perf_counter()
        detections, state = predict(variables, state, inputs)
        detections = jax.tree.map(lambda x: np.asarray(x)[0], detections)
        latencies.append(time.perf_counter() - start)
        keep = detections["valid"] & (detections["scores"] >= score_threshold)
        writer.write(
            int(frame["log_time_ns"]),
            detections["boxes"],
            detections["scores"],
            detections["labels"],
            np.asarray(frame["bev2global"], np.float64),
            valid=keep,
        )
        boxes_written += int(keep.sum())
    return boxes_written, latencies


# ---------------------------------------------------------------------------- export
# A serving artifact of the one-frame predict that runs without this package:
# `jax.export` of the jitted frame step, called as
#   detections, state = exported.call(params, state, frame)
# with plain dicts only (no BEVState, no Flax), so a server needs jax and numpy alone
# (scripts/run_exported.py). The parameters are an argument, not constants: the artifact
# stays small (MiB of StableHLO, not the weights) and the weights can be swapped.
EXPORT_FORMAT = "bevjax-exported-predict/1"
EXPORT_ARTIFACT = "predict.jaxexport"  # Exported.serialize() bytes
EXPORT_PARAMS = "params.npz"  # flat {"params/encoder/.../kernel": array}
EXPORT_STATE = "initial_state.npz"  # the empty history state {field: array}
EXPORT_MANIFEST = "predict.json"  # names, shapes, dtypes of every input and output
# Device dtypes of the frame keys (`model_inputs`: floats narrowed to float32).
FRAME_DTYPES = {
    "images": np.uint8,
    "lidar2img": np.float32,
    "bev2global": np.float32,
    "can_bus": np.float32,
    "timestamp": np.float32,
    "scene_id": np.int32,
}


def flatten_variables(variables: Mapping[str, Any]) -> dict[str, Any]:
    """Nested variables {'params': {...}, 'batch_stats': {...}} -> {"params/a/b": leaf}
    (leaves as they are: arrays, or ShapeDtypeStructs of abstract variables)."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(variables)[0]:
        names = [str(getattr(k, "key", k)) for k in path]
        if any("/" in name for name in names):
            raise ValueError(f"variable {names} has a name containing '/'")
        flat["/".join(names)] = leaf
    return flat


def unflatten_variables(flat: Mapping[str, Any]) -> dict[str, Any]:
    """Inverse of `flatten_variables` (values kept as given, arrays or tracers)."""
    nested: dict[str, Any] = {}
    for path, value in flat.items():
        *parents, leaf = path.split("/")
        node = nested
        for name in parents:
            node = node.setdefault(name, {})
        node[leaf] = value
    return nested


def state_to_dict(state: BEVState) -> dict[str, Any]:
    """BEVState -> {field: array} (the exported predict's state layout)."""
    import dataclasses

    return {f.name: getattr(state, f.name) for f in dataclasses.fields(BEVState)}


def state_from_dict(fields: Mapping[str, Any]) -> BEVState:
    """{field: array} -> BEVState; a missing or unknown field raises naming it."""
    import dataclasses

    names = [f.name for f in dataclasses.fields(BEVState)]
    if sorted(fields) != sorted(names):
        raise KeyError(f"state fields {sorted(fields)} != BEVState fields {sorted(names)}")
    return BEVState(**{name: fields[name] for name in names})


def _abstract(tree: Any) -> Any:
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x)), tree)


def export_predict(
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    batch_size: int = 1,
    *,
    platforms: Sequence[str] | None = None,
) -> jax.export.Exported:
    """`jax.export` of the jitted one-frame predict for `batch_size` streams.

    The exported function is `(params, state, frame) -> (detections, state')` on plain
    dicts: params {"params/.../kernel": array} (`flatten_variables(variables)`), state
    {field: array} (`state_to_dict(init_state(config, batch_size))`), frame the batched
    FRAME_KEYS in FRAME_DTYPES (images [B, N, H, W, 3] uint8, ...), detections as from
    `make_predict_fn`. `variables` may be abstract (`jax.eval_shape` of init_params): only
    shapes and dtypes are read. `platforms` e.g. ('cpu', 'cuda') lowers for each (the
    artifact then picks the caller's platform); None = the default backend.
    The frame's values are not checked inside the artifact: `validate_frame` first.
    """
    if batch_size < 1:
        raise ValueError(f"export_predict: batch_size must be >= 1, got {batch_size}")

    # make_predict_fn's predict: its checks see the traced shapes, its jit nests in this one.
    predict = make_predict_fn(config)

    def predict_flat(params, state, frame):
        detections, new_state = predict(unflatten_variables(params), state_from_dict(state), frame)
        return detections, state_to_dict(new_state)

    params = _abstract(flatten_variables(variables))
    state = _abstract(state_to_dict(init_state(config, batch_size)))
    frame = {
        key: jax.ShapeDtypeStruct(shape, FRAME_DTYPES[key])
        for key, shape in _expected_shapes(config, batch_size).items()
    }
    kwargs = {} if platforms is None else {"platforms": tuple(platforms)}
    return jax.export.export(jax.jit(predict_flat), **kwargs)(params, state, frame)


def _spec(tree: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    return {
        key: {"shape": list(np.shape(value)), "dtype": np.dtype(jnp.result_type(value)).name}
        for key, value in tree.items()
    }


def save_exported_predict(
    out_dir: str,
    config: ml_collections.ConfigDict,
    variables: Mapping[str, Any],
    batch_size: int = 1,
    *,
    platforms: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Write the serving artifact of `export_predict` to `out_dir`:

      predict.jaxexport   `Exported.serialize()` (load: `jax.export.deserialize(bytes)`)
      params.npz          the flat parameters (`flatten_variables`), np.load-able
      initial_state.npz   the empty history state for `batch_size` streams
      predict.json        format, batch size, platforms, and name -> shape / dtype of the
                          params, state, frame and detections; class names; the model's
                          image, BEV and camera sizes

    Returns the manifest (the JSON's content).
    """
    import json
    import os

    from bevjax.data.common import CLASS_NAMES

    exported = export_predict(config, variables, batch_size, platforms=platforms)
    params = {k: np.asarray(v) for k, v in flatten_variables(variables).items()}
    for name, value in params.items():
        if value.dtype.kind not in "fiub":  # bfloat16 would not survive np.savez
            raise ValueError(f"parameter {name} has dtype {value.dtype}: export needs float32")
    state = {k: np.asarray(v) for k, v in state_to_dict(init_state(config, batch_size)).items()}
    detections_tree = jax.tree.unflatten(exported.out_tree, exported.out_avals)[0]
    m = config.model
    manifest = {
        "format": EXPORT_FORMAT,
        "call": "detections, state = jax.export.deserialize(bytes).call(params, state, frame)",
        "artifact": EXPORT_ARTIFACT,
        "params_file": EXPORT_PARAMS,
        "initial_state_file": EXPORT_STATE,
        "batch_size": batch_size,
        "platforms": list(exported.platforms),
        "jax_version": jax.__version__,
        "model": {
            "image_hw": list(m.image_hw),
            "bev_hw": list(m.bev_hw),
            "num_cams": int(m.num_cams),
            "max_detections": int(m.max_detections),
            "class_names": list(CLASS_NAMES),
        },
        "frame": _spec(
            {
                k: jax.ShapeDtypeStruct(s, FRAME_DTYPES[k])
                for k, s in _expected_shapes(config, batch_size).items()
            }
        ),
        "state": _spec(state),
        "detections": _spec(detections_tree),
        "num_params": len(params),
    }
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, EXPORT_ARTIFACT), "wb") as f:
        f.write(exported.serialize())
    np.savez(os.path.join(out_dir, EXPORT_PARAMS), **params)
    np.savez_compressed(os.path.join(out_dir, EXPORT_STATE), **state)
    with open(os.path.join(out_dir, EXPORT_MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest
