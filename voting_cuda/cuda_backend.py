"""Build, cache and call the CUDA voting kernel (ransac_kernel.cu) through ctypes.

Why ctypes and not a torch C++ extension: the kernel includes no PyTorch header
and links nothing of PyTorch, so a PyTorch upgrade cannot break it (the published
reference's extension broke with every release: THC removal, ABI changes). It
needs only ``nvcc`` at first use and the NVIDIA driver at run time.

The library is built on first use with nvcc into
``$RGBD_POSE_CACHE_DIR`` (default ``$XDG_CACHE_HOME/rgbd_pose`` or
``~/.cache/rgbd_pose``)``/voting_cuda/<hash>/``, where the hash covers the source,
the nvcc version and the flags; the cudart runtime is linked statically.
Environment: ``RGBD_POSE_NVCC`` (nvcc path), ``RGBD_POSE_CUDA_ARCH`` (e.g. "90" or
"80;90"; default: the architectures of all visible GPUs, else a list of common ones).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("ransac_kernel.cu")
ABI_VERSION = 1
# CUDA 13 dropped sm_50..sm_72; PTX for the newest listed lets newer GPUs JIT it.
DEFAULT_ARCHS = ("75", "80", "86", "89", "90")
MAX_GRID_Y = 65535

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_unavailable: str | None = None
_checked = False


class KernelBuildError(RuntimeError):
    """nvcc is missing or failed; the message carries nvcc's output."""


def find_nvcc() -> str | None:
    for cand in (
        os.environ.get("RGBD_POSE_NVCC"),
        os.path.join(os.environ["CUDA_HOME"], "bin", "nvcc") if os.environ.get("CUDA_HOME") else None,
        shutil.which("nvcc"),
        "/usr/local/cuda/bin/nvcc",
    ):
        if cand and os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    return None


def _archs() -> list[str]:
    """RGBD_POSE_CUDA_ARCH, else every visible GPU's architecture, else DEFAULT_ARCHS."""
    env = os.environ.get("RGBD_POSE_CUDA_ARCH")
    if env:
        return [a.strip() for a in env.replace(",", ";").split(";") if a.strip()]
    if torch.cuda.is_available():
        caps = {torch.cuda.get_device_capability(i) for i in range(torch.cuda.device_count())}
        return [f"{major}{minor}" for major, minor in sorted(caps)]
    return list(DEFAULT_ARCHS)


def _flags(archs: list[str]) -> list[str]:
    flags = ["-O3", "-shared", "-Xcompiler", "-fPIC", "--cudart", "static", "-std=c++17"]
    for a in archs:
        flags += ["-gencode", f"arch=compute_{a},code=sm_{a}"]
    flags += ["-gencode", f"arch=compute_{archs[-1]},code=compute_{archs[-1]}"]
    return flags


def cache_root() -> Path:
    if os.environ.get("RGBD_POSE_CACHE_DIR"):
        return Path(os.environ["RGBD_POSE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "rgbd_pose"


def build(force: bool = False, archs: list[str] | None = None) -> Path:
    """Compile the kernel (or reuse the cached build); return the shared library's path."""
    nvcc = find_nvcc()
    if nvcc is None:
        raise KernelBuildError("nvcc not found (set RGBD_POSE_NVCC or CUDA_HOME, or put nvcc on PATH)")
    archs = archs or _archs()
    flags = _flags(archs)
    version = subprocess.run([nvcc, "--version"], capture_output=True, text=True, check=False).stdout
    key = hashlib.sha256(SOURCE.read_bytes() + version.encode() + " ".join(flags).encode()).hexdigest()[:16]
    out_dir = cache_root() / "voting_cuda" / key
    lib = out_dir / "librgbd_vote.so"
    if lib.exists() and not force:
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    proc = subprocess.run([nvcc, *flags, "-o", tmp, str(SOURCE)], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise KernelBuildError(f"nvcc failed ({proc.returncode}) building {SOURCE.name}:\n{proc.stderr[-4000:]}")
    os.replace(tmp, lib)  # atomic: concurrent builders never load a half-written file
    return lib


def load(path: Path | None = None) -> ctypes.CDLL:
    """Load the library and declare its C signatures (no GPU needed to load)."""
    lib = ctypes.CDLL(str(path or build()))
    vp, i32, f64 = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.rgbd_vote_abi_version.restype = i32
    lib.rgbd_vote_count.argtypes = [vp, vp, vp, vp, vp, i32, i32, i32, f64, vp, vp]
    lib.rgbd_vote_count.restype = i32
    lib.rgbd_vote_count_host.argtypes = [vp, vp, vp, vp, vp, i32, i32, i32, f64, vp]
    lib.rgbd_vote_count_host.restype = None
    lib.rgbd_vote_device_count.argtypes = [ctypes.POINTER(i32)]
    lib.rgbd_vote_device_count.restype = i32
    lib.rgbd_vote_error_string.argtypes = [i32]
    lib.rgbd_vote_error_string.restype = ctypes.c_char_p
    if lib.rgbd_vote_abi_version() != ABI_VERSION:
        raise KernelBuildError(f"kernel ABI {lib.rgbd_vote_abi_version()} != expected {ABI_VERSION}; rebuild")
    return lib


def _ensure() -> ctypes.CDLL | None:
    global _lib, _unavailable, _checked
    with _lock:
        if not _checked:
            _checked = True
            try:
                if not torch.cuda.is_available():
                    raise KernelBuildError("torch reports no CUDA device")
                lib = load()
                n = ctypes.c_int(0)
                err = lib.rgbd_vote_device_count(ctypes.byref(n))
                if err != 0 or n.value == 0:
                    raise KernelBuildError(f"kernel sees no GPU: {lib.rgbd_vote_error_string(err).decode()}")
                _lib = lib
            except (KernelBuildError, OSError) as exc:
                _unavailable = str(exc)
        return _lib


def available() -> bool:
    """True when the kernel is built, loaded and sees a GPU (cached after the first call)."""
    return _ensure() is not None


def unavailable_reason() -> str | None:
    _ensure()
    return _unavailable


def _args(prep):
    pts = prep.points.contiguous()
    dirs = prep.dirs.contiguous()
    valid = prep.valid.to(torch.uint8).contiguous()
    pairs = prep.pairs.to(torch.int64).contiguous()
    pair_ok = prep.pair_ok.to(torch.uint8).contiguous()
    B, N, _ = pts.shape
    K = pairs.shape[1]
    counts = torch.empty((B, K), dtype=torch.int64, device=pts.device)
    return (pts, dirs, valid, pairs, pair_ok), (B, N, K), counts


def count_hypotheses(prep, theta: float) -> torch.Tensor:
    """B x K inlier counts (-1: unusable hypothesis) from the GPU kernel, on the current stream."""
    lib = _ensure()
    if lib is None:
        raise RuntimeError(f"CUDA voting kernel unavailable: {_unavailable}")
    tensors, (B, N, K), counts = _args(prep)
    with torch.cuda.device(counts.device):
        stream = torch.cuda.current_stream(counts.device).cuda_stream
        for b0 in range(0, B, MAX_GRID_Y):  # instances map to gridDim.y, at most 65535
            nb = min(MAX_GRID_Y, B - b0)
            ptrs = [t[b0 : b0 + nb].data_ptr() for t in tensors]
            err = lib.rgbd_vote_count(*ptrs, nb, N, K, float(theta), counts[b0 : b0 + nb].data_ptr(), stream)
            if err != 0:
                raise RuntimeError(f"rgbd_vote_count failed: {lib.rgbd_vote_error_string(err).decode()}")
    return counts


def count_hypotheses_host(prep, theta: float, lib: ctypes.CDLL | None = None) -> torch.Tensor:
    """The kernel's arithmetic run on the CPU (tests without a GPU); CPU tensors only."""
    lib = lib or load()
    tensors, (B, N, K), counts = _args(prep)
    lib.rgbd_vote_count_host(*(t.data_ptr() for t in tensors), B, N, K, float(theta), counts.data_ptr())
    return counts
