"""Property tests of the parsers a user feeds (issue 15): damaged MCAP logs, nuScenes
tables with fields removed, mistyped config overrides, random bytes as a torch
checkpoint. Only the documented errors may escape, never a hang or a bare KeyError,
UnicodeDecodeError or struct.error. Examples are derandomized (the same in CI) and few,
so the file runs in seconds."""

import contextlib
import copy
import io
import json
import os
import shutil
import signal
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap_files import top_level_records, write_scene
from torch_format import save_state_dict

from bevjax import config as config_lib
from bevjax.convert.torch_reader import (
    CheckpointFormatError,
    UnsafeCheckpointError,
    read_torch_checkpoint,
)
from bevjax.data import synthetic
from bevjax.data.common import DataFormatError
from bevjax.data.mcap_io import McapSource
from bevjax.data.nuscenes import REQUIRED_FIELDS, TABLES, NuScenesSource

FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


@contextlib.contextmanager
def time_limit(seconds: float):
    """Raise TimeoutError in the body after `seconds`: a hang fails the example."""

    def expire(*_):
        raise TimeoutError(f"still running after {seconds} s: a hang")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# ------------------------------------------------------------------ MCAP reader
@pytest.fixture(scope="module")
def log(tmp_path_factory) -> tuple[bytes, Path]:
    """A three-keyframe log in small chunks (its bytes) and a scratch directory."""
    directory = tmp_path_factory.mktemp("fuzz_mcap")
    path = write_scene(str(directory / "log.mcap"), 3, chunk_size=4 * 1024)
    return Path(path).read_bytes(), directory


def _damages(size: int, headers: list[int] = ()):
    """A cut, 1-4 flipped bits or an overwritten run of the `size` bytes of a file; half
    the positions fall in `headers` (the bytes of the format's headers, where damage
    reaches the parser rather than a checksum)."""
    position = st.integers(0, size - 1)
    if headers:
        position = st.one_of(position, st.sampled_from(headers))
    return st.one_of(
        st.tuples(st.just("cut"), position),
        st.tuples(
            st.just("flip"),
            st.lists(st.tuples(position, st.integers(0, 7)), min_size=1, max_size=4),
        ),
        st.tuples(st.just("overwrite"), position, st.binary(min_size=1, max_size=64)),
    )


def _damage(data: bytes, damage) -> bytes:
    kind, *args = damage
    if kind == "cut":
        return data[: args[0]]
    out = bytearray(data)
    if kind == "flip":
        for position, bit in args[0]:
            out[position] ^= 1 << bit
    else:
        position, run = args
        out[position : position + len(run)] = run
    return bytes(out[: len(data)])


def _same_frame(damaged: dict, intact: dict) -> bool:
    """Images, geometry and boxes as in the intact log; a velocity may be unknown (NaN)
    next to a skipped part. (can_bus and timestamp are relative to the previous and the
    first keyframe read, so they follow the keyframes lost, by design.)"""
    velocity, expected = damaged["gt_boxes"][:, 7:], intact["gt_boxes"][:, 7:]
    known = ~np.isnan(velocity)
    return (
        np.array_equal(damaged["images"], intact["images"])
        and np.allclose(damaged["lidar2img"], intact["lidar2img"], rtol=1e-6)
        and np.allclose(damaged["bev2global"], intact["bev2global"], rtol=1e-9)
        and np.allclose(damaged["gt_boxes"][:, :7], intact["gt_boxes"][:, :7], rtol=1e-6)
        and np.allclose(velocity[known], expected[known], rtol=1e-6)
        and np.array_equal(damaged["gt_labels"], intact["gt_labels"])
    )


def test_damaged_mcap_logs_give_data_format_errors_or_intact_frames(log):
    """Only DataFormatError escapes; every keyframe read (strictly, or what
    `allow_truncated` keeps) is the intact log's, never one silently changed."""
    data, directory = log
    path = str(directory / "damaged.mcap")
    intact_source = McapSource(str(directory / "log.mcap"))
    intact = {t: intact_source[i] for i, t in enumerate(intact_source.sample_tokens)}
    headers = [o + i for o, _, _ in top_level_records(data) for i in range(9)]
    headers += list(range(len(data) - 64, len(data)))  # the summary's end and the footer

    @settings(FUZZ, max_examples=120)
    @given(damage=_damages(len(data), headers))
    def read_damaged(damage):
        Path(path).write_bytes(_damage(data, damage))
        for allow_truncated in (False, True):
            with time_limit(20):
                try:
                    source = McapSource(path, allow_truncated=allow_truncated)
                    frames = [source[i] for i in range(len(source))]
                except DataFormatError as e:
                    assert path in str(e)
                    continue
            assert allow_truncated or len(frames) == len(intact)
            for token, frame in zip(source.sample_tokens, frames, strict=True):
                assert _same_frame(frame, intact[token]), f"keyframe {token} changed"

    read_damaged()


# ------------------------------------------------------------------ nuScenes tables
@pytest.fixture(scope="module")
def tables(small_synthetic_dataset, tmp_path_factory) -> tuple[str, dict]:
    """A root with a copy of the small dataset's tables, and those tables' rows."""
    version = synthetic.SYNTHETIC_VERSION
    root = str(tmp_path_factory.mktemp("fuzz_tables"))
    shutil.copytree(os.path.join(small_synthetic_dataset, version), os.path.join(root, version))
    rows = {}
    for table in TABLES:
        with open(os.path.join(root, version, f"{table}.json")) as f:
            rows[table] = json.load(f)
    return root, rows


@st.composite
def _removals(draw, rows: dict):
    """(table, record index, fields removed from it)."""
    table = draw(st.sampled_from(TABLES))
    index = draw(st.integers(0, len(rows[table]) - 1))
    fields = draw(st.sets(st.sampled_from(sorted(rows[table][index])), min_size=1))
    return table, index, fields


def test_records_with_fields_removed_give_a_clear_error(tables):
    root, rows = tables
    version = synthetic.SYNTHETIC_VERSION

    @settings(FUZZ, max_examples=100)
    @given(removal=_removals(rows))
    def read_without(removal):
        table, index, fields = removal
        edited = copy.deepcopy(rows[table])
        for field in fields:
            del edited[index][field]
        path = os.path.join(root, version, f"{table}.json")
        with open(path, "w") as f:
            json.dump(edited, f)
        required = fields & {"token", *REQUIRED_FIELDS.get(table, ())}
        try:
            with time_limit(20):
                NuScenesSource(root, version)
            assert not required, f"{table} record {index} without {required} was read"
        except DataFormatError as e:
            if required:
                message = str(e)
                assert f"{table}.json" in message
                assert any(f"has no field {field!r}" in message for field in required)
        finally:
            with open(path, "w") as f:
                json.dump(rows[table], f)

    read_without()


# ------------------------------------------------------------------ config overrides
def _leaves(node, prefix: str = ""):
    for key, value in node.items():
        if hasattr(value, "items"):
            yield from _leaves(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


FIELDS = sorted(_leaves(config_lib.get_config("nano")))
VALUES = ("0", "-1", "1.5", "1e309", "True", "None", "'x'", "abc", "()", "(1, 2)", "[1, 'a']")
# What validate() crashes on (reported; config.py is not this file's to fix): None for
# the fields it does arithmetic or tuple() on, and num_heads=0 (a modulo by zero). The
# xfail tests below keep them in view.
# Once crashes of validate (ZeroDivisionError, bare TypeError), now reported errors.
FOUND_CRASHES = [
    (field, "None")
    for field in (
        "data.image_hw",
        "model.image_hw",
        "model.image_valid_hw",
        "model.embed_dims",
        "model.num_heads",
        "train.clip_length",
    )
] + [("model.num_heads", "0")]


def _typo(key: str, kind: int) -> str:
    return (key, key[:-1], key + "s", key.replace(".", "_", 1))[kind]


def _reported(error: Exception, items: list[str]) -> bool:
    """Whether `error` is what the CLIs report: a ValueError, a KeyError naming the
    key, or ml_collections' TypeError naming the field and both types."""
    if isinstance(error, KeyError):
        return any(item.partition("=")[0] in str(error) for item in items)
    if isinstance(error, TypeError):
        return str(error).startswith("Could not override field")
    return isinstance(error, ValueError)


def test_mistyped_overrides_give_a_reported_error():
    item = st.tuples(st.sampled_from(FIELDS), st.integers(0, 3), st.sampled_from(VALUES))

    @settings(FUZZ, max_examples=300)
    @given(items=st.lists(item, min_size=1, max_size=3))
    def override(items):
        texts = [f"{_typo(key, kind)}={value}" for key, kind, value in items]
        config = config_lib.get_config("nano")
        try:
            config_lib.apply_overrides(config, config_lib.parse_overrides(texts))
            config_lib.validate(config)
        except Exception as e:  # noqa: BLE001 (any other kind is the finding)
            assert _reported(e, texts), f"{texts}: {type(e).__name__}: {e}"

    override()


@pytest.mark.parametrize("key, value", FOUND_CRASHES)
def test_found_validate_crashes_are_reported(key, value):
    config = config_lib.get_config("nano")
    try:
        config_lib.apply_overrides(config, config_lib.parse_overrides([f"{key}={value}"]))
        config_lib.validate(config)
    except Exception as e:  # noqa: BLE001
        assert _reported(e, [f"{key}={value}"]), f"{type(e).__name__}: {e}"


# ------------------------------------------------------------------ torch checkpoints
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> tuple[bytes, Path]:
    """A small mmcv-style checkpoint (its bytes) and a scratch directory."""
    directory = tmp_path_factory.mktemp("fuzz_torch")
    state = {"conv.weight": np.arange(24, dtype=np.float32).reshape(2, 3, 2, 2)}
    path = save_state_dict(directory / "model.pth", {**state, "bn.num": np.int64(3)})
    return path.read_bytes(), directory


def _zip_headers(data: bytes) -> list[int]:
    """The bytes of every local, central-directory and end-of-directory zip header."""
    headers, start = [], data.find(b"PK")
    while start >= 0:
        headers += range(start, min(start + 46, len(data)))
        start = data.find(b"PK", start + 2)
    return headers


def _read_or_refuse(path: Path) -> None:
    for mmap in (True, False):
        try:
            read_torch_checkpoint(path, mmap=mmap)
        except (CheckpointFormatError, UnsafeCheckpointError) as e:
            assert str(path) in str(e)


def test_random_and_damaged_checkpoints_give_only_checkpoint_errors(checkpoint):
    data, directory = checkpoint
    path = directory / "damaged.pth"

    @settings(FUZZ, max_examples=500)
    @given(
        contents=st.one_of(
            st.binary(max_size=600),
            _damages(len(data), _zip_headers(data)).map(lambda damage: _damage(data, damage)),
        )
    )
    def read_damaged(contents):
        path.write_bytes(contents)
        with time_limit(20):
            _read_or_refuse(path)

    read_damaged()


def _central_directory(data: bytes, name: str) -> int:
    """Offset of `name`'s central directory header in the zip `data`."""
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        info = archive.getinfo(name)
    offset = data.index(b"PK\x01\x02")
    while data[offset + 46 : offset + 46 + len(info.orig_filename)] != info.orig_filename.encode():
        offset = data.index(b"PK\x01\x02", offset + 4)
    return offset


@pytest.mark.parametrize(
    "field_offset, value, zip_error",
    [
        (6, 0xFF, "zip file version"),  # version needed to extract: 25.5
        (10, 99, "compression method"),  # compression method 99
        (8, 0x40, "strong encryption"),  # general purpose flags: bit 6
    ],
)
def test_a_damaged_zip_header_is_a_checkpoint_error(checkpoint, field_offset, value, zip_error):
    """Found by the property test: zipfile's NotImplementedError escaped the reader."""
    data, directory = checkpoint
    damaged = bytearray(data)
    header = _central_directory(data, "archive/data.pkl")
    damaged[header + field_offset] = value
    path = directory / "header.pth"
    path.write_bytes(bytes(damaged))
    with pytest.raises(CheckpointFormatError, match=zip_error):
        read_torch_checkpoint(path)
