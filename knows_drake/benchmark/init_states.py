"""Read LIBERO/SafeLIBERO ``.pruned_init`` files without torch and without general unpickling.

A ``.pruned_init`` file is the zip archive that ``torch.save`` writes: ``<prefix>/data.pkl`` (a
pickle) plus, for tensors, raw storage bytes in ``<prefix>/data/<key>``. SafeLIBERO's files pickle a
plain float64 numpy array of shape (episodes, state size); a row is a flattened MuJoCo state
``[time, qpos, qvel]``.

Unpickling runs code named by the file, so ``pickle.load`` on a downloaded file is unsafe. This
reader admits only the few callables that rebuild numpy arrays (and torch tensors, whose storages
it reads itself from the zip as numpy buffers); any other global raises
:class:`ForbiddenPickleGlobalError` naming it.
"""

from __future__ import annotations

import codecs
import io
import pickle
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from numpy._core import multiarray as _np_multiarray

__all__ = [
    "ForbiddenPickleGlobalError",
    "InitStatesFormatError",
    "load_init_states",
    "load_torch_zip_array",
]


class ForbiddenPickleGlobalError(pickle.UnpicklingError):
    """The pickle references a global that the restricted reader does not admit."""


class InitStatesFormatError(ValueError):
    """The file is not a torch zip archive holding one numeric 2-D array."""


@dataclass(frozen=True)
class _TorchStorageType:
    """Stands in for ``torch.<Name>Storage`` in a pickle: only its element type matters."""

    name: str
    dtype: np.dtype


# Typed storage classes that torch.save names in a tensor's persistent id (all numpy-representable).
_TORCH_STORAGE_DTYPES = {
    "DoubleStorage": np.dtype(np.float64),
    "FloatStorage": np.dtype(np.float32),
    "HalfStorage": np.dtype(np.float16),
    "LongStorage": np.dtype(np.int64),
    "IntStorage": np.dtype(np.int32),
    "ShortStorage": np.dtype(np.int16),
    "CharStorage": np.dtype(np.int8),
    "ByteStorage": np.dtype(np.uint8),
    "BoolStorage": np.dtype(np.bool_),
}

# Array element kinds the reader hands back: bool, signed, unsigned, float. Object arrays
# ("O") could smuggle arbitrary pickled objects, so they never get through.
_NUMERIC_KINDS = frozenset("biuf")


def _checked_dtype(*args: Any) -> np.dtype:
    dtype = np.dtype(*args)
    if dtype.hasobject:
        raise ForbiddenPickleGlobalError(f"pickle asks for an object dtype ({dtype!r}); refused")
    return dtype


def _checked_reconstruct(subtype: Any, shape: Any, typecode: Any) -> np.ndarray:
    # numpy pickles arrays as _reconstruct(ndarray, (0,), b"b") followed by __setstate__.
    if subtype is not np.ndarray:
        raise ForbiddenPickleGlobalError(f"numpy _reconstruct of {subtype!r} refused")
    return _np_multiarray._reconstruct(subtype, shape, _checked_dtype(typecode))


def _latin1_encode(text: Any, encoding: str = "utf-8") -> bytes:
    # Protocol-2 pickles spell bytes as _codecs.encode(str, "latin1"); nothing else is needed.
    if not isinstance(text, str) or codecs.lookup(encoding).name != "iso8859-1":
        raise ForbiddenPickleGlobalError(
            f"_codecs.encode is admitted only as encode(str, 'latin1'), got encoding {encoding!r}"
        )
    return text.encode("latin1")


# Which (module, name) globals the reader admits, and what it builds for each. numpy >= 2 moved
# numpy.core to numpy._core; files written with numpy 1.x name the old module.
_ADMITTED_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy._core.multiarray", "_reconstruct"): _checked_reconstruct,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): _checked_dtype,
    ("_codecs", "encode"): _latin1_encode,
    ("collections", "OrderedDict"): OrderedDict,
}
_MODULE_RENAMES = {"numpy.core.multiarray": "numpy._core.multiarray", "numpy.core": "numpy._core"}


class _RestrictedUnpickler(pickle.Unpickler):
    """Rebuilds numpy arrays and torch tensors (as numpy arrays); refuses every other global."""

    def __init__(self, file: io.BytesIO, read_storage: Any) -> None:
        super().__init__(file)
        self._read_storage = read_storage

    def find_class(self, module: str, name: str) -> Any:
        module = _MODULE_RENAMES.get(module, module)
        admitted = _ADMITTED_GLOBALS.get((module, name))
        if admitted is not None:
            return admitted
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_tensor_as_array
        if module == "torch" and name in _TORCH_STORAGE_DTYPES:
            return _TorchStorageType(name, _TORCH_STORAGE_DTYPES[name])
        raise ForbiddenPickleGlobalError(
            f"pickle references the forbidden global {module}.{name}; only numpy array and torch "
            "tensor reconstruction is admitted"
        )

    def persistent_load(self, pid: Any) -> np.ndarray:
        # torch.save writes each tensor storage as ('storage', StorageType, key, location, numel).
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise ForbiddenPickleGlobalError(f"unsupported persistent id {pid!r}")
        _, storage_type, key, _location, numel = pid
        if not isinstance(storage_type, _TorchStorageType):
            raise ForbiddenPickleGlobalError(f"persistent id names {storage_type!r}, not a storage")
        return self._read_storage(str(key), storage_type.dtype, int(numel))


def _rebuild_tensor_as_array(
    storage: np.ndarray,
    storage_offset: int,
    size: tuple[int, ...],
    stride: tuple[int, ...],
    requires_grad: bool = False,
    backward_hooks: Any = None,
    metadata: Any = None,
) -> np.ndarray:
    """What torch._utils._rebuild_tensor_v2 does, producing a numpy array that owns its data."""
    del requires_grad, backward_hooks, metadata  # autograd state has no numpy meaning
    size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
    if len(size) != len(stride) or any(s < 0 for s in size + stride) or storage_offset < 0:
        raise InitStatesFormatError(f"invalid tensor geometry size={size} stride={stride}")
    last = storage_offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True) if n > 0)
    if all(size) and last >= storage.size:
        raise InitStatesFormatError(
            f"tensor reaches element {last} of a storage holding {storage.size}"
        )
    itemsize = storage.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        storage[storage_offset:] if storage.size else storage,
        shape=size,
        strides=tuple(s * itemsize for s in stride),
        writeable=False,
    )
    return np.array(view, copy=True)


def load_torch_zip_array(path: str | Path) -> np.ndarray:
    """Return the numpy array that a torch zip archive at ``path`` holds (tensor or ndarray)."""
    path = Path(path)
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as error:
        raise InitStatesFormatError(
            f"{path} is not a zip archive written by torch.save (legacy torch files are not read)"
        ) from error
    with archive:
        pickles = [n for n in archive.namelist() if PurePosixPath(n).name == "data.pkl"]
        if len(pickles) != 1:
            raise InitStatesFormatError(f"{path} holds {len(pickles)} data.pkl entries, expected 1")
        prefix = PurePosixPath(pickles[0]).parent
        names = set(archive.namelist())
        byteorder_entry = str(prefix / "byteorder")
        byteorder = archive.read(byteorder_entry).decode() if byteorder_entry in names else "little"
        if byteorder not in ("little", "big"):
            raise InitStatesFormatError(f"{path}: unknown byteorder {byteorder!r}")
        storages: dict[str, np.ndarray] = {}

        def read_storage(key: str, dtype: np.dtype, numel: int) -> np.ndarray:
            # Tensors that share a storage must share one buffer, as torch.load would.
            if key not in storages:
                entry = str(prefix / "data" / key)
                if entry not in names:
                    raise InitStatesFormatError(f"{path}: storage {entry} is missing")
                raw = archive.read(entry)
                typed = dtype.newbyteorder("<" if byteorder == "little" else ">")
                if len(raw) != numel * typed.itemsize:
                    raise InitStatesFormatError(
                        f"{path}: storage {key} has {len(raw)} bytes, expected {numel} x {dtype}"
                    )
                storages[key] = np.frombuffer(raw, dtype=typed).astype(dtype, copy=False)
            return storages[key]

        unpickler = _RestrictedUnpickler(io.BytesIO(archive.read(pickles[0])), read_storage)
        try:
            result = unpickler.load()
        except (ForbiddenPickleGlobalError, InitStatesFormatError):
            raise
        except (pickle.UnpicklingError, EOFError, TypeError, ValueError) as error:
            raise InitStatesFormatError(
                f"{path}: cannot rebuild the pickled array: {error}"
            ) from error
    if not isinstance(result, np.ndarray):
        raise InitStatesFormatError(f"{path} holds a {type(result).__name__}, not an array")
    if result.dtype.kind not in _NUMERIC_KINDS:
        raise InitStatesFormatError(f"{path} holds a non-numeric array of dtype {result.dtype}")
    return result


def load_init_states(path: str | Path) -> np.ndarray:
    """Load the initial MuJoCo states of a ``.pruned_init`` file: read-only (N, D) float64.

    Each row is ``[time, qpos, qvel]``, ready for LIBERO's ``env.set_init_state``.
    """
    states = load_torch_zip_array(path)
    if states.ndim != 2 or states.shape[0] == 0 or states.shape[1] < 2:
        raise InitStatesFormatError(
            f"{path} holds an array of shape {states.shape}, expected (episodes, state size)"
        )
    if states.dtype.kind != "f":
        raise InitStatesFormatError(f"{path} holds {states.dtype} states, expected floats")
    if not np.all(np.isfinite(states)):
        raise InitStatesFormatError(f"{path} holds non-finite state values")
    states = np.ascontiguousarray(states, dtype=np.float64)
    states.setflags(write=False)
    return states
