"""The native CPU sparse-conv kernels (native/gather_gemm_scatter.cc) as JAX ops, built on demand.

The C++ file is compiled at first use with the system C++ compiler (`$CXX`, else `c++` / `g++`)
against the XLA FFI headers that jaxlib ships, cached under ~/.cache/largead_jax/native (or
`$LARGEAD_NATIVE_CACHE`) by a hash of the source, the compiler, the flags and the CPU's feature
flags (the build uses -march=native, so a cache shared between different CPUs never runs code
built for another), and registered as XLA custom-call targets for the CPU platform.

`LARGEAD_SPARSE_KERNEL` picks the conv implementation (sparse/ops.conv): `auto` (default: on CPU
the native kernel when it builds, else the pure-XLA blocked loop; on GPU / TPU the neighbour
table), `native` (fail loudly if it cannot be built), `xla`, `table` or `pallas`. A failed
build under `auto` is logged once, with the compiler's message.
"""
from __future__ import annotations

import contextlib
import contextvars
import ctypes
import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from ..common.errors import ExpectedError

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("native") / "gather_gemm_scatter.cc"
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC")
_TARGETS = {"largead_gather_gemm_scatter": "LargeadGatherGemmScatter", "largead_gather_outer": "LargeadGatherOuter"}
MODES = ("auto", "native", "xla", "table", "pallas")


class NativeBuildError(ExpectedError, RuntimeError):
    """The native kernels could not be compiled or loaded."""


_CONFIGURED = contextvars.ContextVar("sparse_kernel", default=None)


@contextlib.contextmanager
def configured(kernel: str):
    """The conv implementation of a job (model.sparse_kernel) for everything traced inside; a
    config other than "auto" wins over LARGEAD_SPARSE_KERNEL, which stays for benchmarks and
    tests that trace outside a job."""
    if kernel not in MODES:
        raise ValueError(f"model.sparse_kernel={kernel!r}: expected one of {MODES}")
    token = _CONFIGURED.set(None if kernel == "auto" else kernel)
    try:
        yield
    finally:
        _CONFIGURED.reset(token)


def mode() -> str:
    if _CONFIGURED.get() is not None:
        return _CONFIGURED.get()
    m = os.environ.get("LARGEAD_SPARSE_KERNEL", "auto").strip().lower()
    if m not in MODES:
        raise ValueError(f"LARGEAD_SPARSE_KERNEL={m!r}: expected one of {MODES}")
    return m


def _compiler() -> str:
    for c in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if c and shutil.which(c):
            return c
    raise NativeBuildError("no C++ compiler found (set CXX, or install g++)")


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    import platform

    return platform.processor() + platform.machine()


def cache_dir() -> Path:
    return Path(os.environ.get("LARGEAD_NATIVE_CACHE", Path.home() / ".cache" / "largead_jax" / "native"))


def build(verbose: bool = False) -> Path:
    """Compile the kernels (if not cached) and return the shared library's path."""
    cxx = _compiler()
    include = jax.ffi.include_dir()
    src = SOURCE.read_bytes()
    key = hashlib.sha256(b"\0".join([src, cxx.encode(), " ".join(FLAGS).encode(), _cpu_flags().encode(),
                                     jax.__version__.encode()])).hexdigest()[:16]
    lib = cache_dir() / f"gather_gemm_scatter-{key}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    # compile to a temporary name, then rename: concurrent first uses never load a partial file
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=lib.parent)
    os.close(fd)
    cmd = [cxx, *FLAGS, "-isystem", include, str(SOURCE), "-o", tmp]
    if verbose:
        log.info("building the native sparse-conv kernels: %s", " ".join(cmd))
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise NativeBuildError(f"compiling {SOURCE} failed ({' '.join(cmd)}):\n{proc.stderr[-4000:]}")
    os.replace(tmp, lib)
    return lib


@functools.cache
def _load() -> str | None:
    """Build and register once per process; None (and one warning) when that fails under auto."""
    try:
        lib = ctypes.cdll.LoadLibrary(str(build(verbose=True)))
        for name, symbol in _TARGETS.items():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
        return str(lib._name)
    except (NativeBuildError, OSError, AttributeError) as e:
        if mode() == "native":
            raise NativeBuildError(f"LARGEAD_SPARSE_KERNEL=native, but the kernels are unavailable: {e}") from e
        log.warning("native sparse-conv kernels unavailable, using the pure-XLA conv: %s", e)
        return None


def available(dtype) -> bool:
    """Whether the native kernels can run features of `dtype` here (CPU backend, float32, built)."""
    return jax.default_backend() == "cpu" and jnp.dtype(dtype) == jnp.float32 and _load() is not None


def use_native(dtype) -> bool:
    """Whether sparse_conv runs the native kernels by default (LARGEAD_SPARSE_KERNEL; trace time)."""
    m = mode()
    if m in ("xla", "table", "pallas"):
        return False
    ok = available(dtype)
    if m == "native" and not ok:
        raise NativeBuildError("LARGEAD_SPARSE_KERNEL=native needs the kernels built (see the warning above), "
                               "float32 features and the CPU backend")
    return ok


def gather_gemm_scatter(init, src, weight, src_idx, dst_idx, offset):
    """init + sum over the blocked pairs p of src[src_idx[p]] @ weight[offset of p's block], added
    at row dst_idx[p]; pairs with an out-of-range row (padding) are skipped. (n_dst, Cout)."""
    call = jax.ffi.ffi_call("largead_gather_gemm_scatter", jax.ShapeDtypeStruct(init.shape, jnp.float32),
                            input_output_aliases={0: 0}, vmap_method="sequential")
    i32 = jnp.int32  # the kernels read int32 rows (a no-op for kernel_map's arrays)
    return call(init, src, weight, src_idx.astype(i32), dst_idx.astype(i32), offset.astype(i32))


def gather_outer(x, dy, in_idx, out_idx, offset, num_offsets: int):
    """(num_offsets, Cin, Cout): per offset k, the sum over its pairs of x[in]^T dy[out]."""
    shape = jax.ShapeDtypeStruct((num_offsets, x.shape[1], dy.shape[1]), jnp.float32)
    i32 = jnp.int32
    return jax.ffi.ffi_call("largead_gather_outer", shape, vmap_method="sequential")(
        x, dy, in_idx.astype(i32), out_idx.astype(i32), offset.astype(i32))
