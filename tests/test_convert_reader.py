"""The torch-free checkpoint reader: the real mmcv checkpoint, every layout torch writes
(built here by a small pure-python torch.save), refusal of code, and clear errors."""

import collections
import json
import mmap
import os
import pickle
import pickletools
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest

from bevjax.convert.torch_reader import (
    CheckpointFormatError,
    UnsafeCheckpointError,
    load_torch_pickle,
    read_torch_checkpoint,
)

REFERENCE = Path(__file__).parent / "fixtures" / "reference" / "66b65f3"
CHECKPOINT = REFERENCE / "official_ckpt.pth"


from torch_format import (  # noqa: E402  (the tests' pure-python torch.save)
    STORAGE_CLASSES,
    Parameter,
    PersistentId,
    Storage,
    Tensor,
    storage_of,
    tensor_of,
    write_checkpoint,
)


def memory_map_of(array: np.ndarray) -> mmap.mmap | None:
    """The mmap at the end of `array`'s base chain, if any."""
    base = array
    while isinstance(base, np.ndarray):
        base = base.base
    if isinstance(base, memoryview):
        base = base.obj
    return base if isinstance(base, mmap.mmap) else None


# ---------------------------------------------------------------------------------------
# The real checkpoint: written by mmcv's save_checkpoint (torch 2.13).


@pytest.fixture(scope="module")
def official() -> dict[str, np.ndarray]:
    return read_torch_checkpoint(CHECKPOINT)


@pytest.fixture(scope="module")
def arch() -> dict:
    return json.loads((REFERENCE / "meta.json").read_text())["arch"]


def test_official_checkpoint_has_one_tensor_per_storage(official):
    # Independent of the reader: the pickle's persistent ids, counted by pickletools.
    with zipfile.ZipFile(CHECKPOINT) as archive:
        opcodes = [op.name for op, _, _ in pickletools.genops(archive.read("archive/data.pkl"))]
        entries = [i for i in archive.infolist() if i.filename.startswith("archive/data/")]
    assert len(official) == opcodes.count("BINPERSID") == len(entries) == 643
    # Each tensor is all of its storage: their bytes add up to the storage entries'.
    assert sum(a.nbytes for a in official.values()) == sum(i.file_size for i in entries)
    prefixes = {key.split(".")[0] for key in official}
    assert prefixes == {"img_backbone", "img_neck", "pts_bbox_head"}


def test_official_checkpoint_shapes_follow_its_architecture(official, arch):
    c, ffn, heads = arch["embed_dims"], arch["ffn_dims"], arch["num_heads"]
    points = arch["points"]
    head = "pts_bbox_head."
    enc = head + "transformer.encoder.layers.0."
    dec = head + "transformer.decoder.layers.0."
    expected = {
        head + "bev_embedding.weight": (arch["bev"] ** 2, c),
        head + "query_embedding.weight": (arch["num_query"], 2 * c),
        head + "positional_encoding.row_embed.weight": (arch["bev"], c // 2),
        head + "transformer.cams_embeds": (arch["num_cams"], c),
        # temporal self-attention: offsets for the 2 stacked BEV queues, from [prev, cur]
        enc + "attentions.0.sampling_offsets.weight": (2 * heads * points["tsa"] * 2, 2 * c),
        enc + "attentions.1.deformable_attention.sampling_offsets.weight": (
            heads * points["sca"] * 2,
            c,
        ),
        enc + "ffns.0.layers.0.0.weight": (ffn, c),
        enc + "ffns.0.layers.1.weight": (c, ffn),
        dec + "attentions.0.attn.in_proj_weight": (3 * c, c),
        dec + "attentions.1.sampling_offsets.weight": (heads * points["dec"] * 2, c),
        head + "cls_branches.0.6.weight": (10, c),
        "img_backbone.conv1.weight": (arch["backbone"]["base_channels"], 3, 7, 7),
        "img_neck.lateral_convs.0.conv.weight": (
            arch["backbone"]["neck"]["out_channels"],
            arch["backbone"]["neck"]["in_channels"][0],
            1,
            1,
        ),
    }
    assert {key: official[key].shape for key in expected} == expected
    layers = {
        int(re.match(r".*\.encoder\.layers\.(\d+)\.", k)[1])
        for k in official
        if ".encoder.layers." in k
    }
    assert layers == set(range(arch["enc_layers"]))
    branches = {int(k.split(".")[2]) for k in official if k.startswith(head + "cls_branches.")}
    assert branches == set(range(arch["dec_layers"]))


def test_official_checkpoint_dtypes(official):
    counters = {k: v for k, v in official.items() if k.endswith("num_batches_tracked")}
    assert len(counters) == 53  # the ResNet-50's BatchNorms
    for key, value in counters.items():
        assert value.shape == () and value.dtype == np.int64, key
    for key, value in official.items():
        if key not in counters:
            assert value.dtype == np.float32 and np.isfinite(value).all(), key


def test_official_checkpoint_values_are_the_reference_inputs(official):
    with np.load(REFERENCE / "official_ref.npz") as ref:
        pairs = {
            "inputs.bev_queries": "pts_bbox_head.bev_embedding.weight",
            "inputs.object_query_embeds": "pts_bbox_head.query_embedding.weight",
        }
        for ref_key, key in pairs.items():
            assert ref[ref_key].dtype == official[key].dtype
            np.testing.assert_array_equal(
                ref[ref_key].view(np.uint32), official[key].view(np.uint32)
            )


def test_official_checkpoint_is_memory_mapped_without_copies(official):
    # torch pads the *local* zip headers to align data; the central directory has no extra.
    with zipfile.ZipFile(CHECKPOINT) as archive:
        assert all(not info.extra for info in archive.infolist())
    maps = {id(memory_map_of(v)) for v in official.values()}
    assert None not in {memory_map_of(v) for v in official.values()}
    assert len(maps) == 1  # one map of the file shared by all arrays
    weight = official["img_backbone.conv1.weight"]
    assert not weight.flags.writeable and weight.flags.c_contiguous

    copied = read_torch_checkpoint(CHECKPOINT, mmap=False)
    assert copied.keys() == official.keys()
    for key, value in copied.items():
        assert memory_map_of(value) is None and value.flags.writeable, key
        np.testing.assert_array_equal(value, official[key], err_msg=key)


def test_official_checkpoint_meta_and_metadata():
    checkpoint = load_torch_pickle(CHECKPOINT)
    meta = json.loads((REFERENCE / "meta.json").read_text())
    assert set(checkpoint) == {"meta", "state_dict"}
    assert checkpoint["meta"]["mmdet_version"] == meta["versions"]["mmdet"]
    assert checkpoint["meta"]["bevformer_commit"] == meta["commit"]
    assert "pts_bbox_head" in checkpoint["meta"]["config"]
    state_dict = checkpoint["state_dict"]
    assert isinstance(state_dict, collections.OrderedDict)
    assert state_dict._metadata[""] == {"version": 1}  # mmcv's BUILD-set attribute


def test_reading_never_imports_torch():
    code = "\n".join(
        [
            "import sys",
            "class BlockTorch:",
            "    attempts = []",
            "    def find_spec(self, name, path=None, target=None):",
            "        if name.split('.')[0] == 'torch':",
            "            BlockTorch.attempts.append(name)",
            "            raise ImportError('torch is blocked in this test')",
            "sys.meta_path.insert(0, BlockTorch())",
            "from bevjax.convert.torch_reader import read_torch_checkpoint",
            f"state = read_torch_checkpoint({str(CHECKPOINT)!r})",
            "assert 'torch' not in sys.modules and not BlockTorch.attempts, BlockTorch.attempts",
            "print(len(state))",
        ]
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=Path(__file__).parent.parent,
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "643"


# ---------------------------------------------------------------------------------------
# Layouts torch writes, from the pure-python writer above.


@pytest.mark.parametrize("dtype", list(STORAGE_CLASSES), ids=lambda d: d.name)
def test_every_storage_dtype_round_trips(tmp_path, rng, dtype):
    if dtype == np.bool_:
        values = rng.random((3, 5)) > 0.5
    elif dtype.kind in "iu":
        info = np.iinfo(dtype)
        values = rng.integers(info.min, info.max, (3, 5), dtype=dtype, endpoint=True)
    else:
        values = rng.normal(size=(3, 5)).astype(dtype)
    path = write_checkpoint(tmp_path / "x.pth", {"w": tensor_of("0", values)})
    state = read_torch_checkpoint(path)
    assert state["w"].dtype == dtype and state["w"].shape == (3, 5)
    np.testing.assert_array_equal(state["w"].view(np.uint8), values.view(np.uint8))
    assert memory_map_of(state["w"]) is not None


def test_strides_offsets_and_shared_storage(tmp_path):
    data = np.arange(24, dtype=np.float32)
    storage = storage_of("0", data)
    grid = data.reshape(4, 6)
    state = {
        "grid": Tensor(storage, 0, (4, 6), (6, 1)),
        "transposed": Tensor(storage, 0, (6, 4), (1, 6)),
        "rows_1_2": Tensor(storage, 6, (2, 6), (6, 1)),
        "every_other": Tensor(storage, 1, (4, 3), (6, 2)),
        "scalar": Tensor(storage, 5, (), ()),
        "column": Tensor(storage, 2, (4, 1), (6, 99)),  # size-1 dims' strides do not matter
        "empty": Tensor(storage, 0, (0, 3), (3, 1)),
        "own_empty": tensor_of("1", np.zeros((2, 0), np.float32)),
    }
    path = write_checkpoint(tmp_path / "x.pth", state)
    out = read_torch_checkpoint(path)
    expected = {
        "grid": grid,
        "transposed": grid.T,
        "rows_1_2": grid[1:3],
        "every_other": grid[:, 1::2],
        "scalar": np.float32(5),
        "column": grid[:, 2:3],
        "empty": np.zeros((0, 3), np.float32),
        "own_empty": np.zeros((2, 0), np.float32),
    }
    for key, want in expected.items():
        assert out[key].shape == np.shape(want) and out[key].dtype == np.float32, key
        np.testing.assert_array_equal(out[key], want, err_msg=key)
    # Contiguous tensors are views of one storage in the file's map, as in torch.
    assert np.shares_memory(out["grid"], out["rows_1_2"])
    assert memory_map_of(out["scalar"]) is memory_map_of(out["grid"]) is not None
    assert out["transposed"].flags.c_contiguous  # non-contiguous ones are copied


def test_big_endian_file(tmp_path, rng):
    values = {
        "f32": rng.normal(size=(2, 3)).astype(np.float32),
        "i64": rng.integers(-(2**40), 2**40, (4,)),
        "bf16": rng.normal(size=(5,)).astype(ml_dtypes.bfloat16),
        "f16": np.float16([1.5, -2.25, 65504]),
        "u8": np.arange(7, dtype=np.uint8),
    }
    state = {key: tensor_of(str(i), v) for i, (key, v) in enumerate(values.items())}
    path = write_checkpoint(tmp_path / "big.pth", state, byteorder="big")
    with zipfile.ZipFile(path) as archive:  # the writer did store big-endian bytes
        assert archive.read("archive/data/0")[:4] == values["f32"].astype(">f4").tobytes()[:4]
    out = read_torch_checkpoint(path)
    for key, want in values.items():
        assert out[key].dtype == want.dtype and out[key].dtype.isnative, key
        np.testing.assert_array_equal(out[key], want, err_msg=key)


def test_untyped_storage_with_rebuild_v3(tmp_path):
    # torch >= 2.3 writes dtypes without a legacy storage class this way.
    values = np.array([[1, 65535], [300, 7]], dtype=np.uint16)
    storage = Storage("0", "UntypedStorage", values.reshape(-1).view(np.uint8))
    path = write_checkpoint(
        tmp_path / "v3.pth",
        {"w": Tensor(storage, 0, (2, 2), (2, 1), rebuild="_rebuild_tensor_v3", dtype="uint16")},
    )
    out = read_torch_checkpoint(path)
    assert out["w"].dtype == np.uint16
    np.testing.assert_array_equal(out["w"], values)


def test_state_dict_wrappers_and_parameters(tmp_path, rng):
    weight = rng.normal(size=(3, 2)).astype(np.float32)
    state_dict = collections.OrderedDict(
        [("fc.weight", Parameter(tensor_of("0", weight))), ("fc.bias", tensor_of("1", weight[0]))]
    )
    state_dict._metadata = collections.OrderedDict([("", {"version": 1})])
    meta = {
        "mmdet_version": "2.28.2",
        "CLASSES": ("car", "truck"),
        "epoch": 24,
        "best": np.float64(0.41),  # numpy scalars pickle through numpy.dtype and _codecs
        "flags": {b"raw", 3},
    }
    mmcv = write_checkpoint(tmp_path / "mmcv.pth", {"meta": meta, "state_dict": state_dict})
    detectron = write_checkpoint(
        tmp_path / "d2.pth", {"model": state_dict, "iteration": 5, "optimizer": {}}
    )
    bare = write_checkpoint(tmp_path / "bare.pth", {**state_dict, "note": "not a tensor"})
    for path in (mmcv, detectron, bare):
        state = read_torch_checkpoint(path)
        assert list(state) == ["fc.weight", "fc.bias"], path.name
        np.testing.assert_array_equal(state["fc.weight"], weight)
        np.testing.assert_array_equal(state["fc.bias"], weight[0])
    loaded = load_torch_pickle(mmcv)
    assert {k: v for k, v in loaded["meta"].items() if k != "best"} == {
        k: v for k, v in meta.items() if k != "best"
    }
    assert loaded["meta"]["best"] == np.float64(0.41) and type(loaded["meta"]["best"]) is np.float64
    assert loaded["state_dict"]._metadata == {"": {"version": 1}}


def test_compressed_entries_and_another_folder(tmp_path, rng):
    values = rng.normal(size=(64, 8)).astype(np.float32)
    path = write_checkpoint(
        tmp_path / "z.pth",
        {"w": tensor_of("0", values), "n": tensor_of("1", np.int64(3))},
        compression=zipfile.ZIP_DEFLATED,
        folder="my_model",
    )
    with zipfile.ZipFile(path) as archive:
        assert archive.getinfo("my_model/data/0").compress_type == zipfile.ZIP_DEFLATED
    out = read_torch_checkpoint(path)  # mmap=True falls back to reading compressed entries
    np.testing.assert_array_equal(out["w"], values)
    assert out["n"].shape == () and out["n"].dtype == np.int64 and out["n"] == 3
    assert memory_map_of(out["w"]) is None and out["w"].flags.writeable


# ---------------------------------------------------------------------------------------
# Refusing code.


def call_pickle(module: str, name: str, *arguments: str) -> bytes:
    """Protocol-2 pickle of the call `module.name(*arguments)`, opcode by opcode."""
    pushed = b"".join(
        pickle.BINUNICODE + len(text).to_bytes(4, "little") + text
        for text in (argument.encode() for argument in arguments)
    )
    return b"".join(
        [
            pickle.PROTO + b"\x02",
            pickle.GLOBAL + f"{module}\n{name}\n".encode(),
            pickle.MARK + pushed + pickle.TUPLE,
            pickle.REDUCE,
            pickle.STOP,
        ]
    )


class RunsShell:
    def __init__(self, command: str):
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


def test_checkpoint_that_runs_a_command_is_refused(tmp_path):
    pwned = tmp_path / "pwned"
    command = f"touch {pwned}"
    # Hidden after a real tensor, as a poisoned download would be.
    state = {"w": tensor_of("0", np.ones(3, np.float32)), "x": RunsShell(command)}
    path = write_checkpoint(tmp_path / "evil.pth", state)
    system = f"{os.system.__module__}.system"  # 'posix.system' on Linux
    for reader in (read_torch_checkpoint, load_torch_pickle):
        with pytest.raises(UnsafeCheckpointError, match=re.escape(f"'{system}'")) as err:
            reader(path)
        assert str(path) in str(err.value) and "must never run code" in str(err.value)
    assert not pwned.exists()


@pytest.mark.parametrize(
    ("module", "name"),
    [
        ("builtins", "eval"),
        ("__builtin__", "getattr"),
        ("copyreg", "_reconstructor"),
        ("numpy", "load"),
        ("torch", "load"),
        ("torch._utils", "_rebuild_qtensor"),
    ],
)
def test_any_global_outside_the_allow_list_is_refused(tmp_path, module, name):
    path = write_checkpoint(
        tmp_path / "evil.pth", pickle_bytes=call_pickle(module, name, "print(1)")
    )
    with pytest.raises(UnsafeCheckpointError, match=re.escape(f"'{module}.{name}'")):
        load_torch_pickle(path)


def test_allowed_globals_cannot_be_misused(tmp_path):
    # builtins.bytes(n) would allocate n bytes; _codecs.encode only turns latin-1 text to bytes.
    for pickled in (
        call_pickle("__builtin__", "bytes", "x"),
        call_pickle("_codecs", "encode", "x", "rot13"),
        call_pickle("numpy", "dtype", "O"),
    ):
        path = write_checkpoint(tmp_path / "misuse.pth", pickle_bytes=pickled)
        with pytest.raises(CheckpointFormatError, match="malformed"):
            load_torch_pickle(path)
    path = write_checkpoint(
        tmp_path / "fine.pth", pickle_bytes=call_pickle("_codecs", "encode", "x")
    )
    assert load_torch_pickle(path) == b"x"
    # BUILD cannot change the stand-in of a storage class: FloatStorage.dtype = torch.int8.
    set_dtype = b"".join(
        [
            pickle.PROTO + b"\x02",
            pickle.GLOBAL + b"torch\nFloatStorage\n",
            pickle.NONE + pickle.EMPTY_DICT,
            pickle.SHORT_BINUNICODE + b"\x05dtype" + pickle.GLOBAL + b"torch\nint8\n",
            pickle.SETITEM + pickle.TUPLE2 + pickle.BUILD + pickle.STOP,
        ]
    )
    path = write_checkpoint(tmp_path / "build.pth", pickle_bytes=set_dtype)
    with pytest.raises(CheckpointFormatError, match="BUILD"):
        load_torch_pickle(path)


# ---------------------------------------------------------------------------------------
# Clear errors, each naming the file.


def test_legacy_and_non_zip_files(tmp_path):
    legacy = tmp_path / "legacy.pth"
    legacy.write_bytes(pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2) + b"\x80\x02junk" * 9)
    with pytest.raises(CheckpointFormatError, match="legacy") as err:
        read_torch_checkpoint(legacy)
    assert str(legacy) in str(err.value) and "torch >= 1.6" in str(err.value)
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(CheckpointFormatError, match="not a zip archive"):
        read_torch_checkpoint(text)


def test_zip_without_data_pkl(tmp_path):
    path = tmp_path / "other.zip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("archive/version", "3\n")
    with pytest.raises(CheckpointFormatError, match=re.escape(f"'{path}'") + ".*data.pkl"):
        read_torch_checkpoint(path)


@pytest.mark.parametrize("mmap_entries", [True, False])
def test_truncated_or_missing_storage(tmp_path, mmap_entries):
    state = {"w": tensor_of("0", np.arange(10, dtype=np.float32))}
    short = write_checkpoint(tmp_path / "short.pth", state, cut={"0": 12})
    with pytest.raises(CheckpointFormatError, match=r"holds 12 bytes.*needs 40.*truncated"):
        read_torch_checkpoint(short, mmap=mmap_entries)

    storage = storage_of("0", np.arange(10, dtype=np.float32))
    beyond = write_checkpoint(tmp_path / "beyond.pth", {"w": Tensor(storage, 8, (4,), (1,))})
    with pytest.raises(CheckpointFormatError, match=r"needs 12 float32 elements.*truncated"):
        read_torch_checkpoint(beyond, mmap=mmap_entries)

    missing = write_checkpoint(tmp_path / "missing.pth", state)
    with zipfile.ZipFile(missing) as archive:
        pickled = archive.read("archive/data.pkl")
    missing = write_checkpoint(missing, pickle_bytes=pickled)  # no data/ entries
    with pytest.raises(CheckpointFormatError, match=r"no entry 'archive/data/0'"):
        read_torch_checkpoint(missing, mmap=mmap_entries)


def test_corrupted_entry_is_caught_when_read_into_memory(tmp_path):
    path = write_checkpoint(tmp_path / "x.pth", {"w": tensor_of("0", np.zeros(64, np.float32))})
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("archive/data/0")
    data = bytearray(path.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + 100] ^= 0xFF  # inside the entry
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointFormatError, match=r"'archive/data/0' is corrupted.*CRC"):
        read_torch_checkpoint(path, mmap=False)
    assert read_torch_checkpoint(path)["w"].view(np.uint8)[100] == 0xFF  # mapped: unchecked


def test_unknown_persistent_id(tmp_path):
    path = write_checkpoint(tmp_path / "pid.pth", {"w": PersistentId(("module", "foo"))})
    with pytest.raises(CheckpointFormatError, match=r"persistent id of unknown kind 'module'"):
        read_torch_checkpoint(path)


def test_missing_file_names_it(tmp_path):
    path = tmp_path / "nowhere" / "model.pth"
    with pytest.raises(FileNotFoundError, match=re.escape(str(path))):
        read_torch_checkpoint(path)
