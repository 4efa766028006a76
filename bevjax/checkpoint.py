"""Checkpoints: the orbax training checkpoints of a run, and model-variables checkpoints.

- *Training checkpoints* (`Checkpointer`, WORKDIR/checkpoints): the whole `TrainState`
  and the data iterator state of a step, saved asynchronously and atomically; the loop
  (`bevjax.loop`) resumes from the latest complete one.
- *Variables checkpoints* (`save_variables`): what `scripts/import_checkpoint.py`
  writes: `bevjax_variables.json` (format, the config the variables belong to, free
  metadata such as an import report) and `variables/` (an orbax PyTree checkpoint),
  written into a temporary directory and renamed when complete, so a killed save never
  leaves a directory that looks complete.

`load_variables(path, config)` reads the model variables ({'params', 'batch_stats'}) out
of either kind and restores them into the shapes of `config.model` (a clear error names
the first parameter that does not fit): `experiments.evaluate --checkpoint`,
`experiments.train --init_from`, the demo and `scripts/predict_mcap.py` use it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

FORMAT = "bevjax-variables"
FORMAT_VERSION = 1
MANIFEST = "bevjax_variables.json"


class CheckpointError(ValueError):
    """A checkpoint that is missing, incomplete or does not fit the config."""


def _abstract_variables(config: ml_collections.ConfigDict) -> dict[str, Any]:
    from bevjax import predict

    return jax.eval_shape(lambda r: predict.init_params(config, r), jax.random.key(0))


def _path_of(path: tuple) -> str:
    return "/".join(str(getattr(k, "key", k)) for k in path)


def _check_fits(variables: Any, abstract: Any, source: str) -> None:
    have = {_path_of(p): np.shape(x) for p, x in jax.tree_util.tree_flatten_with_path(variables)[0]}
    want = {_path_of(p): x.shape for p, x in jax.tree_util.tree_flatten_with_path(abstract)[0]}
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    wrong = sorted(p for p in set(want) & set(have) if tuple(have[p]) != tuple(want[p]))
    if missing or extra or wrong:
        details = []
        if missing:
            details.append(f"missing {missing[:3]}{' ...' if len(missing) > 3 else ''}")
        if extra:
            details.append(f"not in the model {extra[:3]}{' ...' if len(extra) > 3 else ''}")
        if wrong:
            p = wrong[0]
            details.append(
                f"{p} is {list(have[p])} in the checkpoint, {list(want[p])} in the model"
            )
        raise CheckpointError(
            f"{source} does not fit config.model ({'; '.join(details)}): is the config the "
            "one the checkpoint was made with?"
        )


def is_variables_checkpoint(path: str) -> bool:
    return os.path.isfile(os.path.join(path, MANIFEST))


def save_variables(
    directory: str,
    variables: Mapping[str, Any],
    config: ml_collections.ConfigDict,
    metadata: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> str:
    """Write `variables` ({'params', 'batch_stats'}) of `config` as a variables checkpoint.

    Atomic: everything goes into a sibling temporary directory that is renamed to
    `directory` at the end. An existing `directory` is an error unless `overwrite`.
    Returns the absolute path.
    """
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)
    if os.path.exists(directory) and not overwrite:
        raise FileExistsError(f"{directory} exists (pass overwrite=True to replace it)")
    _check_fits(variables, _abstract_variables(config), "the variables to save")
    parent = os.path.dirname(directory)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=os.path.basename(directory) + ".partial-", dir=parent)
    try:
        arrays = jax.tree.map(lambda x: np.asarray(x), dict(variables))
        checkpointer = ocp.StandardCheckpointer()
        checkpointer.save(os.path.join(staging, "variables"), arrays)
        checkpointer.wait_until_finished()
        checkpointer.close()
        manifest = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "config": json.loads(config.to_json()),
            "metadata": dict(metadata or {}),
        }
        with open(os.path.join(staging, MANIFEST), "w") as f:
            json.dump(manifest, f, indent=1, default=str)
        if os.path.exists(directory):
            shutil.rmtree(directory)
        os.replace(staging, directory)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return directory


def read_manifest(path: str) -> dict[str, Any]:
    """The manifest of a variables checkpoint (format, config, metadata)."""
    manifest_path = os.path.join(path, MANIFEST)
    try:
        with open(manifest_path) as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise CheckpointError(
            f"{path}: not a bevjax variables checkpoint (no {MANIFEST})"
        ) from None
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{manifest_path}: corrupt manifest ({error})") from None
    if manifest.get("format") != FORMAT:
        raise CheckpointError(
            f"{manifest_path}: format {manifest.get('format')!r}, expected {FORMAT!r}"
        )
    if int(manifest.get("version", 0)) > FORMAT_VERSION:
        raise CheckpointError(
            f"{manifest_path}: version {manifest['version']} is newer than this bevjax "
            f"({FORMAT_VERSION})"
        )
    return manifest


def load_config(path: str) -> ml_collections.ConfigDict:
    """The config stored with a variables checkpoint (the one it was made for), with the
    keys a newer bevjax added filled in from its preset's defaults (`config.complete`)."""
    from bevjax import config as config_lib

    return config_lib.complete(ml_collections.ConfigDict(read_manifest(path)["config"]))


def _warn_if_model_differs(path: str, stored: Mapping[str, Any], config) -> None:
    """Same shapes but other switches (e.g. an official checkpoint run with the exact
    warp): allowed, since that may be the experiment, but said."""
    ours = json.loads(config.model.to_json())
    theirs = stored.get("model", {})
    differ = sorted(k for k in ours if k in theirs and ours[k] != theirs[k])
    if differ:
        logging.warning(
            "%s was made for a config whose model differs in %s; running it with this config",
            path,
            ", ".join(f"{k}={theirs[k]!r} (now {ours[k]!r})" for k in differ[:8]),
        )


def load_variables(
    path: str, config: ml_collections.ConfigDict, step: int | None = None
) -> tuple[dict[str, Any], int | None]:
    """Model variables {'params', 'batch_stats'} from a variables checkpoint or a training
    checkpoint directory -> (variables, step; None for a variables checkpoint), on the
    first local device, in the shapes of `config.model`."""
    import orbax.checkpoint as ocp

    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    abstract = _abstract_variables(config)
    if is_variables_checkpoint(path):
        _warn_if_model_differs(path, read_manifest(path)["config"], config)
        if step is not None:
            raise CheckpointError(f"{path} is a variables checkpoint: it has no steps")
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        target = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), abstract
        )
        checkpointer = ocp.StandardCheckpointer()
        try:
            stored = checkpointer.metadata(os.path.join(path, "variables"))
            stored_tree = getattr(stored, "item_metadata", stored)
            stored_tree = getattr(stored_tree, "tree", stored_tree)
            _check_fits(stored_tree, abstract, path)
            variables = checkpointer.restore(os.path.join(path, "variables"), target)
        finally:
            checkpointer.close()
        return dict(variables), None
    return _load_training_variables(path, config, step)


# ------------------------------------------------------------ training checkpoints
def _data_state_to_json(data_state: Any) -> dict[str, Any]:
    """A grain iterator state (dict, bytes or str) as a JSON-serialisable dict."""
    if data_state is None:
        return {"kind": "none"}
    if isinstance(data_state, bytes):
        return {"kind": "bytes", "value": data_state.decode("utf-8")}
    if isinstance(data_state, str):
        return {"kind": "str", "value": data_state}
    return {"kind": "json", "value": json.loads(json.dumps(data_state))}


def _gather_data_states(data_state: Any) -> dict[str, Any]:
    """The JSON data state to save: this process's iterator state, or under N processes
    {'kind': 'per_process', 'value': [state of process 0, ..., N - 1]} (each process
    reads its own slice of the data, so each has its own position)."""
    stored = _data_state_to_json(data_state)
    if jax.process_count() == 1:
        return stored
    from jax.experimental import multihost_utils

    text = np.frombuffer(json.dumps(stored).encode("utf-8"), np.uint8)
    lengths = multihost_utils.process_allgather(np.int32(text.size))
    padded = np.zeros(int(np.max(lengths)), np.uint8)
    padded[: text.size] = text
    rows = multihost_utils.process_allgather(padded)
    value = [
        json.loads(bytes(row[: int(n)]).decode("utf-8"))
        for row, n in zip(rows, np.asarray(lengths).reshape(-1), strict=True)
    ]
    return {"kind": "per_process", "value": value}


def _data_state_of_this_process(stored: Mapping[str, Any], where: str) -> Any:
    """This process's iterator state from what `_gather_data_states` saved; a checkpoint
    saved by another number of processes is refused (its positions are per process)."""
    processes = jax.process_count()
    if stored.get("kind") == "per_process":
        states = stored["value"]
        if len(states) != processes:
            raise CheckpointError(
                f"{where}: the data positions were saved by {len(states)} processes, this run "
                f"has {processes}; resume with {len(states)} processes (or start a new workdir)"
            )
        return _data_state_from_json(states[jax.process_index()])
    if processes > 1 and stored.get("kind") != "none":
        raise CheckpointError(
            f"{where}: the data position was saved by one process, this run has {processes}; "
            "resume it with one process (or start a new workdir)"
        )
    return _data_state_from_json(stored)


def _data_state_from_json(stored: Mapping[str, Any]) -> Any:
    kind = stored.get("kind")
    if kind == "none":
        return None
    if kind == "bytes":
        return stored["value"].encode("utf-8")
    if kind in ("str", "json"):
        return stored["value"]
    raise ValueError(f"checkpoint data state: unknown kind {kind!r}")


@dataclasses.dataclass
class Checkpointer:
    """orbax `CheckpointManager`: asynchronous, atomic (written to a temporary directory
    and renamed when complete, so an interrupted save is never listed), keeping the last
    `keep` steps. Each checkpoint holds the `TrainState` and the data iterator state
    (under multi-process one per process, in the one JSON item that process 0 writes;
    every process calls `save` and `restore`).

    Once a save has completed, the SHA-256 of each of its files goes to
    `DIRECTORY/bevjax_sha256/STEP.json`; `restore` checks them first, so a flipped byte
    is a `CheckpointError` naming the file instead of silently changed weights (a step
    saved by a run killed before its digests were written restores unchecked).
    """

    directory: str
    keep: int = 3
    async_save: bool = True

    def __post_init__(self):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = os.path.abspath(self.directory)
        options = ocp.CheckpointManagerOptions(
            max_to_keep=self.keep,
            create=True,
            enable_async_checkpointing=self.async_save,
            # Leftovers of a save killed half-way are removed, never read.
            cleanup_tmp_directories=True,
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options)
        self._unsealed: set[int] = set()

    # -- digests of finished steps
    def _digest_path(self, step: int) -> str:
        return os.path.join(self.directory, "bevjax_sha256", f"{int(step)}.json")

    def _seal_finished(self) -> None:
        """Write the digests of the saves that have completed (process 0) and drop those
        of steps orbax has since deleted."""
        finished = set(self.all_steps())
        if jax.process_index() == 0:
            for step in sorted(self._unsealed & finished):
                step_dir = os.path.join(self.directory, str(step))
                if os.path.isdir(step_dir):
                    path = self._digest_path(step)
                    os.makedirs(os.path.dirname(path), exist_ok=True)
                    tmp = f"{path}.tmp"
                    with open(tmp, "w") as f:
                        json.dump(_tree_digests(step_dir), f, indent=0, sort_keys=True)
                    os.replace(tmp, path)
            digests = os.path.join(self.directory, "bevjax_sha256")
            if os.path.isdir(digests):
                for name in os.listdir(digests):
                    if name.endswith(".json") and int(name[: -len(".json")]) not in finished:
                        os.remove(os.path.join(digests, name))
        self._unsealed -= finished

    def verify(self, step: int) -> bool:
        """Check step `step` against its digests; False when it has none, a
        CheckpointError naming the first file that differs or is missing."""
        path = self._digest_path(step)
        if not os.path.isfile(path):
            return False
        with open(path) as f:
            expected = json.load(f)
        step_dir = os.path.join(self.directory, str(step))
        actual = _tree_digests(step_dir)
        for name, digest in sorted(expected.items()):
            if name not in actual:
                raise CheckpointError(f"checkpoint {step_dir}: {name} is missing")
            if actual[name] != digest:
                raise CheckpointError(
                    f"checkpoint {step_dir}: {name} is corrupt (its SHA-256 differs from the "
                    f"one written when the step was saved, {path})"
                )
        return True

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state: Any, data_state: Any = None) -> bool:
        """Start saving `state` (one copy, not the pmap stack) at `step`."""
        ocp = self._ocp
        self._seal_finished()
        self._unsealed.add(int(step))
        return self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=ocp.args.JsonSave(_gather_data_states(data_state)),
            ),
            force=True,
        )

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, Any]:
        """(state, data_state) of `step` (default: the latest complete one).

        abstract_state: `jax.eval_shape` of the state, leaves `jax.ShapeDtypeStruct` with
        the shardings to restore into (see `abstract_train_state`).
        """
        ocp = self._ocp
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no complete checkpoint in {self.directory}")
        self._check_params_fit(step, abstract_state)
        if not self.verify(step):
            logging.warning(
                "checkpoint %s/%d has no digests: restored unchecked", self.directory, step
            )
        restored = self.manager.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract_state),
                data=ocp.args.JsonRestore(),
            ),
        )
        where = f"checkpoint {self.directory}/{step}"
        return restored["state"], _data_state_of_this_process(restored["data"], where)

    def _check_params_fit(self, step: int, abstract_state: Any) -> None:
        """The stored parameters against the ones `abstract_state` expects, from the
        checkpoint's metadata: a checkpoint of another model is a one-line CheckpointError
        naming the first parameter that differs (orbax's own error is a pytree dump)."""
        want = getattr(abstract_state, "params", None)
        try:
            stored = self._ocp.StandardCheckpointer().metadata(
                os.path.join(self.directory, str(step), "state")
            )
        except Exception:  # noqa: BLE001 - no readable metadata: orbax's restore will say
            return
        tree = getattr(stored, "item_metadata", stored)
        tree = getattr(tree, "tree", tree)
        if want is not None and isinstance(tree, Mapping) and "params" in tree:
            _check_fits(tree["params"], want, f"checkpoint {self.directory}/{step}")

    def wait(self) -> None:
        self.manager.wait_until_finished()
        self._seal_finished()

    def close(self) -> None:
        self.wait()
        self.manager.close()


def _tree_digests(root: str) -> dict[str, str]:
    """{path relative to root: SHA-256} of every file below `root`."""
    digests = {}
    for folder, _, files in os.walk(root):
        for name in files:
            path = os.path.join(folder, name)
            digests[os.path.relpath(path, root)] = _sha256(path)
    return digests


def abstract_train_state(make_state: Callable[[], Any], sharding: jax.sharding.Sharding) -> Any:
    """`jax.eval_shape` of `make_state` with every leaf given `sharding` (no allocation)."""
    shapes = jax.eval_shape(make_state)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes)


def _load_training_variables(
    checkpoint_dir: str, config: ml_collections.ConfigDict, step: int | None
) -> tuple[dict[str, Any], int]:
    from bevjax import train as train_lib

    _, make_state = train_lib.optimizer_and_state_fn(config)
    checkpointer = Checkpointer(checkpoint_dir, keep=1000)
    try:
        if checkpointer.latest_step() is None:
            raise CheckpointError(
                f"{checkpoint_dir}: neither a variables checkpoint ({MANIFEST}) nor a training "
                "checkpoint directory with a complete step"
            )
        abstract = abstract_train_state(
            make_state, jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        )
        state, _ = checkpointer.restore(abstract, step)
    finally:
        checkpointer.close()
    return state.variables, int(state.step)


# ------------------------------------------------------------------ import
def _sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def import_official_checkpoint(
    checkpoint: str,
    out: str,
    config,
    *,
    allow_missing: bool = False,
    overwrite: bool = False,
) -> dict:
    """What scripts/import_checkpoint.py does: read an official `checkpoint` (.pth, torch
    zip format, never executed), map it onto `config.model` (`convert.import_state_dict`)
    and write the variables checkpoint `out` with the import report in its metadata.

    Returns the report (its text summary, the source, its sha256, counts, missing,
    unused). Raises
    ValueError when parameters are missing and not `allow_missing`, and
    `convert.CheckpointMismatchError` on a tensor that does not fit; nothing is written
    then.
    """
    from bevjax import convert

    state_dict = convert.read_torch_checkpoint(checkpoint)
    variables, report = convert.import_state_dict(state_dict, config, fill_missing=allow_missing)
    if report.missing and not allow_missing:
        raise ValueError(
            f"{report.summary()}\n{len(report.missing)} bevjax parameters have no source in "
            f"{checkpoint}; pass --allow_missing to keep them freshly initialised (e.g. when "
            "importing a backbone alone)"
        )
    summary = {
        "report": report.summary(),
        "source": os.path.abspath(checkpoint),
        "source_sha256": _sha256(checkpoint),
        "imported": len(report.imported),
        "ignored": len(report.ignored),
        "missing": report.missing,
        "unused": report.unused,
    }
    metadata = {"import_report": {k: v for k, v in summary.items() if k != "report"}}
    save_variables(out, variables, config, metadata, overwrite=overwrite)
    return summary
