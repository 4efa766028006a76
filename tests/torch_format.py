"""A pure-python torch.save for tests: the zip layout and the pickle opcodes torch writes,
without torch (tests/test_convert_reader.py, tests/test_reference_compat.py)."""

import collections
import dataclasses
import io
import pickle
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np


@dataclasses.dataclass(frozen=True)
class Global:
    """A global as a pickle names it; written as a GLOBAL opcode without importing it."""

    module: str
    name: str

    def __call__(self, *args):  # pickle only writes reductions whose function is callable
        raise TypeError(f"{self.module}.{self.name} is a stand-in")


@dataclasses.dataclass(eq=False)
class Storage:
    """Storage `key`: `data` holds its elements, saved as torch.<storage_class>."""

    key: str
    storage_class: str
    data: np.ndarray


@dataclasses.dataclass(eq=False)
class Tensor:
    """A strided view into `storage`, pickled as torch pickles a tensor."""

    storage: Storage
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]
    rebuild: str = "_rebuild_tensor_v2"
    dtype: str | None = None  # only for _rebuild_tensor_v3


@dataclasses.dataclass(eq=False)
class Parameter:
    """nn.Parameter(tensor), pickled as torch pickles it."""

    data: Tensor


@dataclasses.dataclass(eq=False)
class PersistentId:
    """Any persistent id, to write ids of kinds torch never writes."""

    pid: tuple


STORAGE_CLASSES = {
    np.dtype(np.float16): "HalfStorage",
    np.dtype(ml_dtypes.bfloat16): "BFloat16Storage",
    np.dtype(np.float32): "FloatStorage",
    np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.bool_): "BoolStorage",
    np.dtype(np.uint8): "ByteStorage",
    np.dtype(np.int8): "CharStorage",
    np.dtype(np.int16): "ShortStorage",
    np.dtype(np.int32): "IntStorage",
    np.dtype(np.int64): "LongStorage",
}


def storage_of(key: str, values: np.ndarray) -> Storage:
    values = np.ascontiguousarray(values).reshape(-1)
    return Storage(key, STORAGE_CLASSES[values.dtype], values)


def tensor_of(key: str, values: np.ndarray) -> Tensor:
    """A contiguous tensor that owns storage `key`."""
    values = np.asarray(values)
    strides = np.zeros(values.shape, np.uint8).strides  # row-major, in elements
    return Tensor(storage_of(key, values), 0, values.shape, strides)


class TorchPickler(pickle._Pickler):
    """Protocol-2 pickler that writes tensors, parameters and storages as torch.save does.

    The pure-python pickler, because only it lets `save_global` be replaced: the C one
    insists on importing each global it writes.
    """

    def __init__(self, file: io.BytesIO):
        super().__init__(file, protocol=2)
        self.storages: dict[str, Storage] = {}

    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            self.storages[obj.key] = obj
            return ("storage", Global("torch", obj.storage_class), obj.key, "cpu", obj.data.size)
        if isinstance(obj, PersistentId):
            return obj.pid
        return None

    def reducer_override(self, obj):
        if isinstance(obj, Global):
            return obj.name  # "save as a global": handled by save_global below
        if isinstance(obj, Tensor):
            args = (obj.storage, obj.offset, obj.size, obj.stride, False)
            if obj.rebuild == "_rebuild_tensor_v3":
                args += (collections.OrderedDict(), Global("torch", obj.dtype))
            else:
                args += (collections.OrderedDict(),)
            return Global("torch._utils", obj.rebuild), args
        if isinstance(obj, Parameter):
            return Global("torch._utils", "_rebuild_parameter"), (
                obj.data,
                True,
                collections.OrderedDict(),
            )
        return NotImplemented

    def save_global(self, obj, name=None):
        if isinstance(obj, Global):
            self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())
            self.memoize(obj)
            return
        super().save_global(obj, name)


def write_checkpoint(
    path: Path,
    obj: object = None,
    *,
    pickle_bytes: bytes | None = None,
    byteorder: str = "little",
    compression: int = zipfile.ZIP_STORED,
    folder: str = "archive",
    cut: dict[str, int] | None = None,
) -> Path:
    """torch.save's zip layout under `folder/`; `cut[key]` keeps only that many bytes."""
    storages: dict[str, Storage] = {}
    if pickle_bytes is None:
        buffer = io.BytesIO()
        pickler = TorchPickler(buffer)
        pickler.dump(obj)
        pickle_bytes, storages = buffer.getvalue(), pickler.storages
    with zipfile.ZipFile(path, "w", compression) as archive:
        archive.writestr(f"{folder}/data.pkl", pickle_bytes)
        archive.writestr(f"{folder}/byteorder", byteorder)
        order = ">" if byteorder == "big" else "<"
        for key, storage in storages.items():
            # In the file's byte order, swapped as unsigned ints so that bfloat16 swaps too.
            data, width = storage.data, storage.data.dtype.itemsize
            if width > 1:
                data = data.view(f"u{width}").astype(f"{order}u{width}")
            raw = data.tobytes()[: (cut or {}).get(key)]
            archive.writestr(f"{folder}/data/{key}", raw)
        archive.writestr(f"{folder}/version", "3\n")
    return path


def save_state_dict(path: Path, state_dict: dict[str, np.ndarray]) -> Path:
    """`state_dict` as an mmcv checkpoint ({'meta': {}, 'state_dict': OrderedDict})."""
    tensors = collections.OrderedDict(
        (key, tensor_of(str(i), np.asarray(value)))
        for i, (key, value) in enumerate(state_dict.items())
    )
    return write_checkpoint(Path(path), {"meta": {}, "state_dict": tensors})
