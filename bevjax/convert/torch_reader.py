"""Read PyTorch checkpoints into numpy arrays, without torch and without running their code.

The format, written by `torch.save` since torch 1.6: a zip archive whose entries sit under
one top folder of any name (`archive/` here)::

    archive/data.pkl      pickle (protocol 2) of the saved object
    archive/data/<key>    raw bytes of storage <key>: stored uncompressed, 64-byte aligned
    archive/byteorder     'little' or 'big' (absent in older files, which are little-endian)
    archive/version, archive/.format_version, ...

In `data.pkl` a tensor is the call `torch._utils._rebuild_tensor_v2(storage, storage_offset,
size, stride, requires_grad, backward_hooks[, metadata])`. Its storage is a pickle
*persistent id* `('storage', storage_type, key, location, numel)`: `storage_type` is a
global such as `torch.FloatStorage` that fixes the dtype, and `numel` counts its elements
(for `torch.storage.UntypedStorage` it counts bytes and `_rebuild_tensor_v3` names the
dtype). Offsets, sizes and strides count elements, row-major, as in numpy. Parameters wrap
a tensor in `torch._utils._rebuild_parameter`; state dicts are `collections.OrderedDict`s,
whose `_metadata` attribute (mmcv, torch) comes through the pickle BUILD opcode.

Safety: unpickling calls whatever globals a pickle names, so an ordinary `pickle.load` of
a downloaded checkpoint can run any code. Here the pickle may name only the globals of
`_allowed_globals` (the tensor and parameter rebuilds, storage and dtype names,
`collections.OrderedDict`, and the few inert builtins and numpy scalar pieces that
protocol 2 needs), each mapped to a function of this module or an inert marker. Any other
global raises `UnsafeCheckpointError` before anything is called. torch is never imported.

Memory: with `mmap=True` each storage stored uncompressed is a view of one read-only
memory map of the file, so a 2 GB checkpoint costs address space, not RAM, until its
values are used; the map lives as long as an array refers to it.
"""

import collections
import dataclasses
import io
import math
import mmap as mmap_lib
import os
import pickle
import struct
import zipfile
import zlib
from collections.abc import Callable
from typing import Any

import ml_dtypes
import numpy as np

__all__ = [
    "CheckpointFormatError",
    "UnsafeCheckpointError",
    "load_torch_pickle",
    "read_torch_checkpoint",
]


class UnsafeCheckpointError(ValueError):
    """The checkpoint's pickle names a global outside the allow-list (it could run code)."""


class CheckpointFormatError(ValueError):
    """The file is not a readable torch zip checkpoint: legacy, truncated or malformed."""


# torch.save before 1.6 (or with _use_new_zipfile_serialization=False) writes a stream of
# pickles that starts with this number, pickled as the 10-byte LONG1 below.
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_MAGIC_PICKLED = b"\x8a\x0a" + _LEGACY_MAGIC.to_bytes(10, "little")

# torch dtype name (as `torch.<name>` globals spell it) -> numpy dtype.
_TORCH_DTYPES: dict[str, np.dtype] = {
    "bool": np.dtype(np.bool_),
    "uint8": np.dtype(np.uint8),
    "int8": np.dtype(np.int8),
    "int16": np.dtype(np.int16),
    "int32": np.dtype(np.int32),
    "int64": np.dtype(np.int64),
    "uint16": np.dtype(np.uint16),
    "uint32": np.dtype(np.uint32),
    "uint64": np.dtype(np.uint64),
    "float16": np.dtype(np.float16),
    "float32": np.dtype(np.float32),
    "float64": np.dtype(np.float64),
    "complex64": np.dtype(np.complex64),
    "complex128": np.dtype(np.complex128),
    "bfloat16": np.dtype(ml_dtypes.bfloat16),
    "float8_e4m3fn": np.dtype(ml_dtypes.float8_e4m3fn),
    "float8_e5m2": np.dtype(ml_dtypes.float8_e5m2),
    "float8_e4m3fnuz": np.dtype(ml_dtypes.float8_e4m3fnuz),
    "float8_e5m2fnuz": np.dtype(ml_dtypes.float8_e5m2fnuz),
}

# Legacy typed storage class -> torch dtype name of its elements.
_STORAGE_DTYPES: dict[str, str] = {
    "BoolStorage": "bool",
    "ByteStorage": "uint8",
    "CharStorage": "int8",
    "ShortStorage": "int16",
    "IntStorage": "int32",
    "LongStorage": "int64",
    "HalfStorage": "float16",
    "BFloat16Storage": "bfloat16",
    "FloatStorage": "float32",
    "DoubleStorage": "float64",
    "ComplexFloatStorage": "complex64",
    "ComplexDoubleStorage": "complex128",
}

# Reading a stored entry into memory (mmap=False, or compressed) goes in chunks this big.
_READ_CHUNK_BYTES = 1 << 24

# What zipfile raises for a bad CRC, a broken compressed stream or a cut-off entry, and
# for damaged headers: an unknown version, compression method or encryption flag
# (NotImplementedError, RuntimeError), an offset before the start of the file (OSError
# from the seek), a name flagged UTF-8 that is not.
_ZIP_READ_ERRORS = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    NotImplementedError,
    RuntimeError,
    OSError,
    UnicodeDecodeError,
)


# ---------------------------------------------------------------------------------------
# Inert stand-ins for the globals a checkpoint may name.


def _refuse_build(self: object, state: object) -> None:
    # Without this, BUILD could set the fields even of a frozen slotted dataclass.
    raise ValueError(f"a BUILD (set state) of {type(self).__name__}, which takes none")


@dataclasses.dataclass(frozen=True, slots=True)
class _Callable:
    """An allowed global that the pickle may call (REDUCE): `function`, nothing else."""

    name: str
    function: Callable[..., object]
    __setstate__ = _refuse_build

    def __call__(self, *args: object) -> object:
        return self.function(*args)


@dataclasses.dataclass(frozen=True, slots=True)
class _StorageType:
    """A storage class global (`torch.FloatStorage`, ...): the dtype of its elements."""

    name: str
    dtype: np.dtype
    __setstate__ = _refuse_build


@dataclasses.dataclass(frozen=True, slots=True)
class _TorchDtype:
    """A dtype global (`torch.float32`, ...), as `_rebuild_tensor_v3` receives it."""

    name: str
    dtype: np.dtype
    __setstate__ = _refuse_build


@dataclasses.dataclass(frozen=True, slots=True)
class _TensorClass:
    """`torch.Tensor` or `torch.nn.parameter.Parameter`, as `_rebuild_from_type_v2` names it."""

    name: str
    __setstate__ = _refuse_build


@dataclasses.dataclass(frozen=True, slots=True, eq=False)
class _Storage:
    """One storage of the checkpoint: its bytes `raw [nbytes] uint8` and its element dtype."""

    key: str
    dtype: np.dtype
    raw: np.ndarray
    __setstate__ = _refuse_build


@dataclasses.dataclass(slots=True)
class _NumpyDtypeSpec:
    """`numpy.dtype(code, align, copy)` as a pickled numpy scalar makes it; BUILD then sets
    the byte order. Only the scalar reconstruction below ever consumes it."""

    code: str
    byteorder: str = "="

    def __setstate__(self, state: object) -> None:
        # numpy's dtype state: (version, byteorder, subarray, names, fields, elsize, ...).
        if not (isinstance(state, tuple) and len(state) >= 2 and state[1] in ("<", ">", "|", "=")):
            raise ValueError(f"a numpy dtype state {state!r} that is not a plain byte order")
        self.byteorder = state[1]


def _numpy_dtype(code: object, align: object = False, copy: object = False) -> _NumpyDtypeSpec:
    if not isinstance(code, str):
        raise ValueError(f"numpy.dtype of {type(code).__name__}, not of a type code")
    dtype = np.dtype(code)
    if dtype.kind not in "biufc" or dtype.fields is not None or dtype.subdtype is not None:
        raise ValueError(f"numpy scalar of dtype {code!r}, not a plain number")
    return _NumpyDtypeSpec(code)


def _numpy_scalar(spec: object, data: object = None) -> np.generic:
    if not isinstance(spec, _NumpyDtypeSpec) or not isinstance(data, bytes):
        raise ValueError("numpy scalar without a numpy dtype and its bytes")
    dtype = np.dtype(spec.code)
    if spec.byteorder in ("<", ">"):
        dtype = dtype.newbyteorder(spec.byteorder)
    return np.frombuffer(data, dtype, count=1)[0]


def _latin1_bytes(text: object, encoding: object = "latin1") -> bytes:
    # Protocol 2 has no opcode for bytes: it pickles them as _codecs.encode(text, 'latin1').
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise ValueError("_codecs.encode of anything but latin-1 text")
    return text.encode("latin1")


def _empty_bytes(*args: object) -> bytes:
    # Protocol 2 pickles b'' as builtins.bytes(); refuse bytes(n), which allocates n bytes.
    if args:
        raise ValueError("builtins.bytes with arguments")
    return b""


# ---------------------------------------------------------------------------------------
# The zip container.


class _TorchArchive:
    """The zip container of one checkpoint: its data.pkl, byte order and storage entries."""

    def __init__(
        self, path: str, zip_file: zipfile.ZipFile, file: io.BufferedReader, use_mmap: bool
    ):
        self.path = path
        self._zip = zip_file
        self._file = file
        self._use_mmap = use_mmap
        self._map: mmap_lib.mmap | None = None
        self._file_size = os.fstat(file.fileno()).st_size

        tops = [
            name
            for name in zip_file.namelist()
            if name.count("/") == 1 and name.endswith("/data.pkl")
        ]
        if not tops:
            raise CheckpointFormatError(
                f"cannot read {path!r}: it is a zip archive without a '<folder>/data.pkl' entry, "
                "so not a torch.save checkpoint"
            )
        if len(tops) > 1:
            raise CheckpointFormatError(
                f"cannot read {path!r}: it holds several checkpoints ({tops})"
            )
        self.prefix = tops[0][: -len("data.pkl")]
        self.big_endian = self._read_byteorder() == "big"

    def _read_byteorder(self) -> str:
        if self.prefix + "byteorder" not in self._zip.NameToInfo:
            return "little"
        byteorder = self._read_member(self.prefix + "byteorder").decode("ascii", "replace").strip()
        if byteorder not in ("little", "big"):
            raise CheckpointFormatError(
                f"cannot read {self.path!r}: its byteorder entry says {byteorder!r}, "
                "not 'little' or 'big'"
            )
        return byteorder

    def read_pickle(self) -> bytes:
        return self._read_member(self.prefix + "data.pkl")

    def _read_member(self, name: str) -> bytes:
        try:
            return self._zip.read(name)
        except _ZIP_READ_ERRORS as err:
            raise self._corrupted(name, err) from err

    def _corrupted(self, name: str, err: Exception) -> CheckpointFormatError:
        return CheckpointFormatError(
            f"cannot read {self.path!r}: entry {name!r} is corrupted ({type(err).__name__}: {err})"
        )

    def storage_bytes(self, key: str, nbytes: int) -> np.ndarray:
        """The bytes `[>= nbytes] uint8` of storage `key`: a view of the file's memory map
        when the entry is stored uncompressed and mmap is on, else a writable copy."""
        name = f"{self.prefix}data/{key}"
        try:
            info = self._zip.getinfo(name)
        except KeyError:
            raise CheckpointFormatError(
                f"cannot read {self.path!r}: storage {key!r} has no entry {name!r} "
                "(truncated or corrupted file)"
            ) from None
        if info.file_size < nbytes:
            raise CheckpointFormatError(
                f"cannot read {self.path!r}: entry {name!r} holds {info.file_size} bytes but its "
                f"storage needs {nbytes} (truncated or corrupted file)"
            )
        if self._use_mmap and info.compress_type == zipfile.ZIP_STORED:
            return self._mapped_entry(info)
        return self._read_entry(info)

    def _mapped_entry(self, info: zipfile.ZipInfo) -> np.ndarray:
        if self._map is None:
            self._map = mmap_lib.mmap(self._file.fileno(), 0, access=mmap_lib.ACCESS_READ)
        # The data starts after the entry's *local* header, whose extra field (torch pads it
        # to align the data) may differ from the one in the central directory.
        header = self._map[info.header_offset : info.header_offset + 30]
        if len(header) < 30 or header[:4] != b"PK\x03\x04":
            raise CheckpointFormatError(
                f"cannot read {self.path!r}: entry {info.filename!r} has no local zip header "
                f"at byte {info.header_offset} (corrupted file)"
            )
        flags, method = struct.unpack_from("<HH", header, 6)
        name_len, extra_len = struct.unpack_from("<HH", header, 26)
        if flags & 0x1 or method != zipfile.ZIP_STORED or info.compress_size != info.file_size:
            raise CheckpointFormatError(
                f"cannot read {self.path!r}: entry {info.filename!r} is encrypted or its local "
                "header disagrees with the central directory (corrupted file)"
            )
        start = info.header_offset + 30 + name_len + extra_len
        if start + info.file_size > self._file_size:
            raise CheckpointFormatError(
                f"cannot read {self.path!r}: entry {info.filename!r} runs past the end of the "
                "file (truncated file)"
            )
        return np.frombuffer(self._map, np.uint8, count=info.file_size, offset=start)

    def _read_entry(self, info: zipfile.ZipInfo) -> np.ndarray:
        buffer = bytearray(info.file_size)
        view = memoryview(buffer)
        filled = 0
        try:
            with self._zip.open(info) as entry:
                while filled < info.file_size:
                    count = entry.readinto(view[filled : filled + _READ_CHUNK_BYTES])
                    if not count:
                        raise EOFError(f"it ends after {filled} of its {info.file_size} bytes")
                    filled += count
                entry.read(1)  # reaching the end makes zipfile check the entry's CRC
        except _ZIP_READ_ERRORS as err:
            raise self._corrupted(info.filename, err) from err
        return np.frombuffer(buffer, np.uint8)


# ---------------------------------------------------------------------------------------
# Tensors from storages, and the restricted unpickler.

# The rebuilds `_rebuild_from_type_v2` may call (it wraps them for tensors with attributes).
_TENSOR_REBUILDS = frozenset(
    f"torch._utils.{name}"
    for name in (
        "_rebuild_tensor",
        "_rebuild_tensor_v2",
        "_rebuild_tensor_v3",
        "_rebuild_parameter",
    )
)


class _TensorBuilder:
    """Storages from persistent ids, and the stand-ins of torch._utils' rebuild functions
    (same arguments) that make numpy arrays of them."""

    def __init__(self, archive: _TorchArchive):
        self._archive = archive
        self._path = archive.path
        self._raw_storages: dict[str, np.ndarray] = {}
        self._typed_storages: dict[tuple[str, np.dtype, int], np.ndarray] = {}

    def storage(self, pid: object) -> _Storage:
        if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
            kind = pid[0] if isinstance(pid, tuple) and pid else pid
            raise CheckpointFormatError(
                f"cannot read {self._path!r}: its pickle has a persistent id of unknown kind "
                f"{kind!r} (only ('storage', type, key, location, numel) is known)"
            )
        if len(pid) != 5:
            raise self._malformed(f"a storage id of {len(pid)} fields, not 5: {pid!r}")
        _, storage_type, key, location, numel = pid
        if not isinstance(storage_type, _StorageType):
            raise self._malformed(f"storage {key!r} of type {storage_type!r}, no storage class")
        if not isinstance(key, str) or not isinstance(location, str):
            raise self._malformed(f"a storage id whose key or location is not text: {pid!r}")
        if not isinstance(numel, int) or numel < 0:
            raise self._malformed(f"storage {key!r} with {numel!r} elements")
        nbytes = numel * storage_type.dtype.itemsize
        raw = self._raw_storages.get(key)
        if raw is None:
            raw = self._raw_storages[key] = self._archive.storage_bytes(key, nbytes)
        return _Storage(key, storage_type.dtype, raw[:nbytes])

    def rebuild_tensor(
        self, storage: object, storage_offset: object, size: object, stride: object
    ) -> np.ndarray:
        return self._tensor(storage, None, storage_offset, size, stride)

    def rebuild_tensor_v2(
        self,
        storage: object,
        storage_offset: object,
        size: object,
        stride: object,
        requires_grad: object = False,
        backward_hooks: object = None,
        metadata: object = None,
    ) -> np.ndarray:
        return self._tensor(storage, None, storage_offset, size, stride)

    def rebuild_tensor_v3(
        self,
        storage: object,
        storage_offset: object,
        size: object,
        stride: object,
        requires_grad: object,
        backward_hooks: object,
        dtype: object,
        metadata: object = None,
    ) -> np.ndarray:
        if not isinstance(dtype, _TorchDtype):
            raise self._malformed(f"_rebuild_tensor_v3 with dtype {dtype!r}, not a torch dtype")
        return self._tensor(storage, dtype.dtype, storage_offset, size, stride)

    def rebuild_parameter(
        self,
        data: object,
        requires_grad: object = False,
        backward_hooks: object = None,
        state: object = None,
    ) -> np.ndarray:
        # An nn.Parameter is its tensor plus a training flag, which means nothing here.
        if not isinstance(data, np.ndarray):
            raise self._malformed(f"a Parameter of {type(data).__name__}, not of a tensor")
        return data

    def rebuild_from_type_v2(
        self, func: object, new_type: object, args: object, state: object
    ) -> np.ndarray:
        # torch's path for tensors carrying Python attributes: rebuild the plain tensor and
        # drop the attributes.
        if not (isinstance(func, _Callable) and func.name in _TENSOR_REBUILDS):
            raise self._malformed(f"_rebuild_from_type_v2 by {func!r}, not by a tensor rebuild")
        if not isinstance(new_type, _TensorClass) or not isinstance(args, tuple):
            raise self._malformed(f"_rebuild_from_type_v2 of {new_type!r} with {args!r}")
        return func(*args)

    def _tensor(
        self,
        storage: object,
        dtype: np.dtype | None,
        storage_offset: object,
        size: object,
        stride: object,
    ) -> np.ndarray:
        """The tensor `[*size]` at `storage_offset` with element strides `stride` in `storage`,
        read as `dtype` (default: the storage's): a view if contiguous, else a copy."""
        if not isinstance(storage, _Storage):
            raise self._malformed(f"a tensor whose storage is {type(storage).__name__}")
        dtype = storage.dtype if dtype is None else dtype
        shape, strides = _dims(size), _dims(stride)
        if (
            shape is None
            or strides is None
            or len(shape) != len(strides)
            or not isinstance(storage_offset, int)
            or storage_offset < 0
        ):
            raise self._malformed(
                f"a tensor of storage {storage.key!r} with offset {storage_offset!r}, "
                f"size {size!r} and stride {stride!r}"
            )
        if 0 in shape:
            return np.zeros(shape, dtype)
        flat = self._typed_storage(storage, dtype)
        extent = storage_offset + sum((n - 1) * s for n, s in zip(shape, strides, strict=True)) + 1
        if extent > flat.size:
            raise CheckpointFormatError(
                f"cannot read {self._path!r}: a tensor of shape {shape} needs {extent} "
                f"{dtype.name} elements of storage {storage.key!r} (entry "
                f"{self._archive.prefix}data/{storage.key}), which holds {flat.size} "
                "(truncated or corrupted file)"
            )
        if _is_contiguous(shape, strides):
            return flat[storage_offset : storage_offset + math.prod(shape)].reshape(shape)
        strided = np.lib.stride_tricks.as_strided(
            flat[storage_offset:],
            shape=shape,
            strides=tuple(s * dtype.itemsize for s in strides),
            writeable=False,
        )
        return strided.copy()

    def _typed_storage(self, storage: _Storage, dtype: np.dtype) -> np.ndarray:
        """`storage` as `[n] dtype` in native byte order, made once for all its tensors."""
        cache_key = (storage.key, dtype, storage.raw.size)
        typed = self._typed_storages.get(cache_key)
        if typed is None:
            usable = storage.raw.size // dtype.itemsize * dtype.itemsize
            typed = storage.raw[:usable].view(dtype)
            if self._archive.big_endian and dtype.itemsize > 1:
                typed = typed.byteswap()
            self._typed_storages[cache_key] = typed
        return typed

    def _malformed(self, what: str) -> CheckpointFormatError:
        return CheckpointFormatError(f"cannot read {self._path!r}: its pickle has {what}")


def _allowed_globals(builder: _TensorBuilder) -> dict[str, object]:
    """The only globals a checkpoint may name, as `module.name` -> its inert stand-in."""
    callables: dict[str, Callable[..., object]] = {
        "torch._utils._rebuild_tensor": builder.rebuild_tensor,
        "torch._utils._rebuild_tensor_v2": builder.rebuild_tensor_v2,
        "torch._utils._rebuild_tensor_v3": builder.rebuild_tensor_v3,
        "torch._utils._rebuild_parameter": builder.rebuild_parameter,
        "torch._utils._rebuild_parameter_with_state": builder.rebuild_parameter,
        "torch._tensor._rebuild_from_type_v2": builder.rebuild_from_type_v2,
        "collections.OrderedDict": collections.OrderedDict,
        "_codecs.encode": _latin1_bytes,
        "numpy.dtype": _numpy_dtype,
        "numpy.core.multiarray.scalar": _numpy_scalar,  # numpy 1
        "numpy._core.multiarray.scalar": _numpy_scalar,  # numpy 2
    }
    # Protocol 2 spells the builtins module '__builtin__' (Python 2's name).
    for module in ("builtins", "__builtin__"):
        callables[f"{module}.set"] = set
        callables[f"{module}.frozenset"] = frozenset
        callables[f"{module}.complex"] = complex
        callables[f"{module}.bytes"] = _empty_bytes
    allowed: dict[str, object] = {name: _Callable(name, f) for name, f in callables.items()}

    untyped = _StorageType("UntypedStorage", np.dtype(np.uint8))
    allowed["torch.storage.UntypedStorage"] = allowed["torch.UntypedStorage"] = untyped
    for storage_name, dtype_name in _STORAGE_DTYPES.items():
        allowed[f"torch.{storage_name}"] = _StorageType(storage_name, _TORCH_DTYPES[dtype_name])
    for dtype_name, dtype in _TORCH_DTYPES.items():
        allowed[f"torch.{dtype_name}"] = _TorchDtype(dtype_name, dtype)
    for class_name in ("torch.Tensor", "torch.nn.parameter.Parameter"):
        allowed[class_name] = _TensorClass(class_name)
    return allowed


class _CheckpointUnpickler(pickle.Unpickler):
    """Unpickles data.pkl with only `_allowed_globals`, building tensors as numpy arrays.

    BUILD (set an object's state) can only reach what the allowed globals return: the
    stand-ins above (which refuse it, or for a numpy dtype take only a byte order), dicts,
    lists and sets (which have no state to set),
    OrderedDicts (whose attributes it may set, as mmcv's `_metadata`), numpy scalars, and
    arrays, whose `__setstate__` needs a real numpy dtype that no allowed global returns.
    """

    def __init__(self, archive: _TorchArchive):
        super().__init__(io.BytesIO(archive.read_pickle()), encoding="utf-8")
        self._path = archive.path
        self._builder = _TensorBuilder(archive)
        self._globals = _allowed_globals(self._builder)

    def find_class(self, module: str, name: str) -> object:
        qualified = f"{module}.{name}"
        allowed = self._globals.get(qualified)
        if allowed is not None:
            return allowed
        if module == "torch" or module.startswith("torch."):
            what = (
                "a torch object this reader does not rebuild (it reads dense tensors, "
                "parameters and plain containers)"
            )
        else:
            what = "not a tensor or a plain container (a checkpoint must never run code)"
        raise UnsafeCheckpointError(
            f"refusing to load {self._path!r}: its pickle asks for the global {qualified!r}, "
            f"which is {what}"
        )

    def persistent_load(self, pid: object) -> _Storage:
        return self._builder.storage(pid)


def _dims(values: object) -> tuple[int, ...] | None:
    """`values` as a tuple of non-negative ints, or None if it is not one."""
    if not isinstance(values, tuple | list):
        return None
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values):
        return None
    return tuple(values)


def _is_contiguous(shape: tuple[int, ...], strides: tuple[int, ...]) -> bool:
    """Row-major contiguous; the stride of a size-1 dim does not matter."""
    expected = 1
    for n, s in zip(reversed(shape), reversed(strides), strict=True):
        if n != 1 and s != expected:
            return False
        expected *= n
    return True


# ---------------------------------------------------------------------------------------
# Public API.


def load_torch_pickle(path: str | os.PathLike, *, mmap: bool = True) -> Any:
    """The whole object a zip-format `torch.save` file holds, with tensors as numpy arrays.

    Containers come back as they were pickled (dict, OrderedDict with its `_metadata`,
    list, tuple, str, int, float, numpy scalars); each tensor or nn.Parameter of shape
    `size` is an `np.ndarray [*size]` of its storage dtype (bool, uint8, int8..int64,
    float16/32/64, complex, `ml_dtypes.bfloat16`, float8) in native byte order.

    Args:
      path: the checkpoint file.
      mmap: memory-map storages stored uncompressed; their contiguous tensors are then
        read-only views of the file (which must not be truncated while they are in use),
        and CRCs are not checked, as that would read it all. Otherwise (and for compressed
        entries) each storage is read into memory, CRC-checked, and the arrays are writable.

    Raises:
      FileNotFoundError: `path` does not exist.
      UnsafeCheckpointError: the pickle names a global outside the allow-list.
      CheckpointFormatError: the file is not a zip (legacy torch format), has no data.pkl,
        a storage entry is missing or too short, or the pickle is malformed.
    """
    path = os.fspath(path)
    with open(path, "rb") as file:
        if not zipfile.is_zipfile(file):
            file.seek(0)
            raise CheckpointFormatError(_not_a_zip_message(path, file.read(32)))
        file.seek(0)
        try:
            zip_file = zipfile.ZipFile(file)
        except _ZIP_READ_ERRORS as err:
            raise CheckpointFormatError(f"cannot read {path!r}: broken zip ({err})") from err
        with zip_file:
            unpickler = _CheckpointUnpickler(_TorchArchive(path, zip_file, file, use_mmap=mmap))
            try:
                return unpickler.load()
            except (UnsafeCheckpointError, CheckpointFormatError):
                raise
            except Exception as err:
                raise CheckpointFormatError(
                    f"cannot read {path!r}: its data.pkl is malformed ({type(err).__name__}: {err})"
                ) from err


def read_torch_checkpoint(path: str | os.PathLike, *, mmap: bool = True) -> dict[str, np.ndarray]:
    """The state dict of a zip-format PyTorch checkpoint, as numpy arrays, without torch.

    The state dict is, in this order: the top-level dict's 'state_dict' entry (mmcv / mmdet
    checkpoints: {'meta', 'state_dict', 'optimizer'}); its 'model' entry if that is a
    dict holding tensors (detectron2 / DD3D); the top-level dict itself if it holds
    tensors. Its non-tensor values are skipped; nothing is flattened.

    Returns:
      {key: array} with the keys as stored; each array has the tensor's shape and storage
      dtype, e.g. `conv.weight [C_out, C_in, kh, kw] float32` and BatchNorm's
      `num_batches_tracked []` (0-d) int64. With `mmap=True` the contiguous tensors of
      uncompressed entries are read-only views of a memory map of the file (see
      `load_torch_pickle`); copy them to modify them.

    Raises:
      FileNotFoundError, UnsafeCheckpointError, CheckpointFormatError: as
        `load_torch_pickle`, and CheckpointFormatError when no dict of tensors is found.
    """
    checkpoint = load_torch_pickle(path, mmap=mmap)
    state_dict = _find_state_dict(checkpoint)
    if state_dict is None:
        raise CheckpointFormatError(
            f"cannot read {os.fspath(path)!r}: it holds a {type(checkpoint).__name__} with no "
            "state dict (a dict of tensors, or a dict whose 'state_dict' or 'model' is one)"
        )
    return {
        key: value
        for key, value in state_dict.items()
        if isinstance(key, str) and isinstance(value, np.ndarray)
    }


def _find_state_dict(checkpoint: object) -> dict | None:
    if not isinstance(checkpoint, dict):
        return None
    if isinstance(checkpoint.get("state_dict"), dict):
        return checkpoint["state_dict"]
    for candidate in (checkpoint.get("model"), checkpoint):
        if isinstance(candidate, dict) and any(
            isinstance(v, np.ndarray) for v in candidate.values()
        ):
            return candidate
    return None


def _not_a_zip_message(path: str, head: bytes) -> str:
    if _LEGACY_MAGIC_PICKLED in head:
        found = "it is a legacy (torch < 1.6) checkpoint"
    else:
        found = "it is not a zip archive, so not a torch >= 1.6 checkpoint"
    return (
        f"cannot read {path!r}: {found}; the legacy/non-zip torch format is not supported. "
        "Load it with torch and re-save it with torch >= 1.6, whose `torch.save(obj, path)` "
        "writes the zip format"
    )
