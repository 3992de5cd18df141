"""Read PyTorch checkpoint files (state dicts of tensors) into numpy, without torch.

Both formats torch.save writes are read: the zip archive (torch >= 1.6) and the legacy
sequence of pickles (older releases, e.g. the EfficientNet-Lite0 .pth shipped on PyPI). Every
pickle of both formats (the legacy header's magic number, protocol and system info, the state
dict, the storage keys; the zip's data.pkl) goes through a restricted unpickler that admits only
what a weights-only checkpoint may contain (tensors, ordered dicts, plain containers), like
`torch.load(..., weights_only=True)`: a file that asks for anything else (a `__reduce__` to
os.system, say) is refused with the file named, and nothing in it runs. When torch is installed
it is used instead (with weights_only=True), and the tests check both agree.
"""
from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile
from pathlib import Path

import numpy as np

from ..common.errors import ExpectedError

_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "LongStorage": np.int64, "IntStorage": np.int32, "ShortStorage": np.int16, "CharStorage": np.int8,
    "ByteStorage": np.uint8, "BoolStorage": np.bool_,
}
_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
# bounds checked before anything is decompressed or allocated (a hostile file claims sizes)
MAX_PICKLE_BYTES = 256 << 20     # the state dict's pickle: names and shapes, not weights
MAX_ENTRY_BYTES = 32 << 30       # one storage (ViT-g's largest is < 1 GiB)
MAX_RATIO = 50                   # torch.save stores tensors uncompressed; a deflated entry 50x smaller is a bomb
MAX_DEPTH = 100                  # containers nested deeper are not a state dict


class TorchCheckpointError(ExpectedError, ValueError):
    pass


class _StorageType:
    def __init__(self, name):
        if name == "BFloat16Storage":
            import ml_dtypes

            self.dtype = np.dtype(ml_dtypes.bfloat16)
        elif name in _DTYPES:
            self.dtype = np.dtype(_DTYPES[name])
        else:
            raise TorchCheckpointError(f"unsupported storage type {name}")


def _rebuild_tensor(storage, offset, size, stride, *unused):
    # as_strided reads whatever memory the numbers point at: check they stay inside the storage
    ok = all(isinstance(v, int) and v >= 0 for v in (offset, *size, *stride)) and len(size) == len(stride)
    if ok and all(n > 0 for n in size):
        ok = offset + sum((n - 1) * st for n, st in zip(size, stride)) < len(storage)
    if not ok:
        raise TorchCheckpointError(f"tensor view (offset {offset}, size {size}, stride {stride}) outside its storage of "
                              f"{len(storage)} elements")
    if int(np.prod(size, dtype=object)) > len(storage):  # a stride-0 view would materialise far more than the file
        raise TorchCheckpointError(f"tensor view of size {size} has more elements than its storage of {len(storage)}")
    if len(size) == 0:
        return storage[offset].copy()
    item = storage.itemsize
    view = np.lib.stride_tricks.as_strided(storage[offset:], shape=tuple(size),
                                           strides=tuple(s * item for s in stride))
    return np.array(view)


def _rebuild_parameter(data, requires_grad, backward_hooks, *unused):
    return data


class _ScriptModule:
    """A module object of a TorchScript archive (torch.jit.save, e.g. OpenAI's CLIP .pt files):
    only its attributes are kept (submodules, tensors, flags); its code is never read or run."""

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise TorchCheckpointError(f"TorchScript module state is a {type(state).__name__}, not a dict")
        self.state = state


def _script_state_dict(root: _ScriptModule) -> dict:
    """The dotted-name tensors of a TorchScript module tree: its state_dict (parameters and buffers)."""
    out, todo = {}, [(root, "", 0)]
    while todo:
        obj, prefix, depth = todo.pop()
        if depth > MAX_DEPTH:
            raise TorchCheckpointError(f"TorchScript modules nested deeper than {MAX_DEPTH}")
        for k, v in obj.state.items():
            if isinstance(v, _ScriptModule):
                todo.append((v, f"{prefix}{k}.", depth + 1))
            elif isinstance(v, (np.ndarray, np.generic)):  # a 0-d tensor comes back as a numpy scalar
                out[f"{prefix}{k}"] = v
    return out


class _Unpickler(pickle.Unpickler):
    def __init__(self, f, load_storage, path, script: bool = False):
        super().__init__(f)
        self._load_storage = load_storage
        self._path = path
        self._script = script  # a TorchScript archive: its module classes become _ScriptModule

    def find_class(self, module, name):
        if self._load_storage is None:  # a header pickle holds plain values only
            raise TorchCheckpointError(f"{self._path}: refusing to unpickle {module}.{name} in a checkpoint header")
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return _rebuild_any
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "torch" and name.endswith("Storage"):
            return _StorageType(name)
        if self._script and (module == "__torch__" or module.startswith("__torch__.")):
            return type(name, (_ScriptModule,), {})
        raise TorchCheckpointError(f"{self._path}: refusing to unpickle {module}.{name} (not a weights-only checkpoint)")

    def persistent_load(self, saved_id):
        if self._load_storage is None or not (isinstance(saved_id, tuple) and saved_id and saved_id[0] == "storage"):
            raise TorchCheckpointError(f"{self._path}: unexpected persistent id {saved_id!r}")
        return self._load_storage(*saved_id[1:])


def _check_zip(z: zipfile.ZipFile, path: Path) -> None:
    """The sizes the zip directory claims, bounded before any entry is read."""
    for info in z.infolist():
        limit = MAX_PICKLE_BYTES if info.filename.endswith(".pkl") else MAX_ENTRY_BYTES
        if info.file_size > limit:
            raise TorchCheckpointError(f"{path}: entry {info.filename} claims {info.file_size} bytes (at most {limit})")
        if info.file_size > (1 << 20) and info.file_size > MAX_RATIO * max(info.compress_size, 1):
            raise TorchCheckpointError(f"{path}: entry {info.filename} inflates {info.compress_size} bytes to "
                                  f"{info.file_size} (a zip bomb; torch.save stores tensors uncompressed)")


def _load_zip(path: Path) -> dict:
    with zipfile.ZipFile(path) as z:
        _check_zip(z, path)
        names = z.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if not pkl:
            raise TorchCheckpointError(f"{path}: zip checkpoint without data.pkl")
        prefix = pkl[0][: -len("data.pkl")]
        cache = {}

        def load_storage(stype, key, location, numel, *rest):
            if key not in cache:
                name = f"{prefix}data/{key}"
                try:
                    size = z.getinfo(name).file_size
                except KeyError:
                    raise TorchCheckpointError(f"{path}: storage {key!r} is not in the archive") from None
                if not isinstance(numel, int) or size != numel * stype.dtype.itemsize:
                    raise TorchCheckpointError(f"{path}: storage {key} claims {numel} elements; its entry holds {size} bytes")
                cache[key] = np.frombuffer(z.read(name), dtype=stype.dtype)
            return cache[key]

        script = any(n.startswith(f"{prefix}code/") for n in names)  # torch.jit.save writes the module's code
        try:
            raw = _Unpickler(io.BytesIO(z.read(pkl[0])), load_storage, path, script).load()
            if isinstance(raw, _ScriptModule):
                return _script_state_dict(raw)
            _check_depth(raw, path)
            return raw
        except TorchCheckpointError as e:
            raise e if str(path) in str(e) else TorchCheckpointError(f"{path}: {e}") from None


def _plain(f, path):
    """One header pickle of a legacy file: plain values only (no class, no persistent id)."""
    return _Unpickler(f, None, path).load()


def _load_legacy(path: Path) -> dict:
    size = path.stat().st_size
    with open(path, "rb") as f:
        if _plain(f, path) != _LEGACY_MAGIC:
            raise TorchCheckpointError(f"{path}: not a PyTorch checkpoint (bad magic number)")
        _plain(f, path)  # protocol version
        _plain(f, path)  # system info
        storages = {}  # key -> (dtype, numel, views)

        def load_storage(stype, key, location, numel, view_metadata):
            if key not in storages:
                storages[key] = {"dtype": stype.dtype, "numel": int(numel), "array": None}
            holder = storages[key]
            return _LazyStorage(holder)

        result = _Unpickler(f, load_storage, path).load()
        keys = _plain(f, path)
        if not isinstance(keys, list) or not all(isinstance(k, str) for k in keys):
            raise TorchCheckpointError(f"{path}: malformed storage key list")
        for key in keys:
            (n,) = struct.unpack("<q", f.read(8))
            if key not in storages:
                raise TorchCheckpointError(f"{path}: storage {key!r} listed but never used by the state dict")
            h = storages[key]
            left = size - f.tell()
            if not 0 <= n * h["dtype"].itemsize <= left:
                raise TorchCheckpointError(f"{path}: storage {key} claims {n} elements; the file has {left} bytes left")
            raw = f.read(n * h["dtype"].itemsize)
            if len(raw) != n * h["dtype"].itemsize:
                raise TorchCheckpointError(f"{path}: truncated (storage {key} has {len(raw)} of {n * h['dtype'].itemsize} bytes)")
            h["array"] = np.frombuffer(raw, dtype=h["dtype"])
    missing = [k for k, h in storages.items() if h["array"] is None]
    if missing:
        raise TorchCheckpointError(f"{path}: storages {missing[:5]} used by the state dict are not in the file")
    try:
        return _resolve(result)
    except TorchCheckpointError as e:
        raise TorchCheckpointError(f"{path}: {e}") from None


class _LazyStorage:
    """Legacy files store the raw data after the pickle: tensors are built once it is read."""

    def __init__(self, holder):
        self.holder = holder


class _Deferred:
    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, size, stride


def _rebuild_any(storage, offset, size, stride, *rest):
    if isinstance(storage, _LazyStorage):
        return _Deferred(storage, offset, tuple(size), tuple(stride))
    return _rebuild_tensor(storage, offset, size, stride)


def _resolve(obj, depth: int = 0):
    if depth > MAX_DEPTH:
        raise TorchCheckpointError(f"containers nested deeper than {MAX_DEPTH} (not a state dict)")
    if isinstance(obj, _Deferred):
        return _rebuild_tensor(obj.storage.holder["array"], obj.offset, obj.size, obj.stride)
    if isinstance(obj, dict):
        return type(obj)((k, _resolve(v, depth + 1)) for k, v in obj.items())
    if isinstance(obj, list):
        return [_resolve(v, depth + 1) for v in obj]
    return obj


def load_state_dict(path, prefer_torch: bool = True) -> dict:
    """{name: np.ndarray} from a PyTorch checkpoint file (a state dict, or a dict holding one
    under 'state_dict' / 'model' / 'model_state', or a TorchScript archive: its module's
    state_dict, as OpenAI's CLIP files are). Every size the file claims is bounded before it is read.
    A zip checkpoint goes through torch.load(weights_only=True) when torch is installed; a
    legacy one always through this module's reader (torch would allocate a claimed storage
    before reading it)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint file not found")
    is_zip = zipfile.is_zipfile(path)
    try:
        script = False
        if is_zip:
            with zipfile.ZipFile(path) as z:
                _check_zip(z, path)
                script = any("/code/" in n or n.startswith("code/") for n in z.namelist())
        # torch.load(weights_only=True) refuses TorchScript archives: this module reads their tensors
        torch = _torch() if prefer_torch and is_zip and not script else None
        raw = _torch_load(torch, path) if torch is not None else _load_zip(path) if is_zip else _load_legacy(path)
    except TorchCheckpointError:
        raise
    except (pickle.UnpicklingError, EOFError, struct.error, zipfile.BadZipFile, ValueError, TypeError,
            AttributeError, IndexError, KeyError, RecursionError, MemoryError) as e:
        raise TorchCheckpointError(f"{path}: unreadable checkpoint ({type(e).__name__}: {str(e)[:300]})") from None
    return {k: np.asarray(v) for k, v in dict(_unwrap(raw, path)).items() if hasattr(v, "shape") or np.isscalar(v)}


def _check_depth(obj, path) -> None:
    """Refuse containers nested deeper than MAX_DEPTH (iteratively: no recursion to exhaust)."""
    todo = [(obj, 0)]
    while todo:
        o, d = todo.pop()
        if d > MAX_DEPTH:
            raise TorchCheckpointError(f"{path}: containers nested deeper than {MAX_DEPTH} (not a state dict)")
        if isinstance(o, dict):
            todo += [(v, d + 1) for v in o.values()]
        elif isinstance(o, (list, tuple)):
            todo += [(v, d + 1) for v in o]


def _torch():
    try:
        import torch
    except ImportError:
        return None
    return torch


def _torch_load(torch, path: Path) -> dict:
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError, EOFError... for bad files
        raise TorchCheckpointError(f"{path}: unreadable or unsafe checkpoint ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:300] if str(e) else ''})") from None
    _check_depth(raw, path)
    out = {}
    for k, v in _unwrap(raw, path).items():
        if isinstance(v, torch.Tensor):
            v = v.detach()  # an nn.Parameter requires grad, and numpy() refuses those
            if v.numel() * v.element_size() > v.untyped_storage().nbytes():
                raise TorchCheckpointError(f"{path}: tensor {k} of size {tuple(v.shape)} has more elements than its "
                                      "storage (a stride-0 view)")
            v = (v.float() if v.dtype == torch.bfloat16 else v).numpy()
        out[k] = v
    return out


def _unwrap(raw, path=""):
    if isinstance(raw, dict):
        for key in ("state_dict", "model", "model_state"):   # model_state: OpenPCDet's checkpoints
            if key in raw and isinstance(raw[key], dict):
                return raw[key]
        return raw
    raise TorchCheckpointError(f"{path}: checkpoint does not hold a state dict")
