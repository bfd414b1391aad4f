"""C++/OpenMP CPU rasterizer (csrc/rasterize_cpu.cpp): built on first use, cached, with a hand-written backward.

The build (~30 s on 2 cores) happens once per combination of everything that goes into it (`build_inputs`:
the source, flags, compiler, torch's version and include paths, Python, the CPU) and is cached under
`<cache>/torch_extensions/<name keyed by them>/` (see mgpp.cache); later processes load it in
milliseconds. The source is compiled from a copy inside that folder, so two checkouts or environments
with the same inputs share one build, and two with different inputs never rebuild each other's
(PyTorch's ninja build rebuilds in place whenever its command line changes, e.g. another include path).
The build and the load run under that folder's file lock: no process loads a library another is
writing. `make` builds it at install time (`python -m mgpp.render.build`).
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import subprocess
import sys
import sysconfig
import threading
import warnings
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from mgpp.cache import cache_root
from mgpp.fileio import atomic_write, file_lock
from mgpp.render.projection import (
    ALPHA_MAX,
    ALPHA_MIN,
    EPS2D,
    EXTENT_MAX,
    FRUSTUM_SLACK,
    RADIUS_MAX,
    T_MIN,
    TILE_SIZE,
    Projected,
)

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("csrc") / "rasterize_cpu.cpp"
CFLAGS = ["-O3", "-march=native", "-fopenmp"]  # -march=native: the cache key includes the CPU
LDFLAGS = ["-fopenmp"]

_lock = threading.Lock()
_module: ModuleType | None = None
_error: str | None = None  # why the build failed, once it has


def _cpu_signature() -> str:
    """CPU model and feature flags: a binary built with -march=native must not be reused on another CPU."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor() or platform.machine()


@functools.cache
def _compiler() -> str:
    """The C++ compiler cpp_extension runs ($CXX, else c++) and its version line."""
    cxx = os.environ.get("CXX", "c++")
    try:
        done = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=30)
        return f"{cxx} {done.stdout.splitlines()[0] if done.stdout else done.returncode}"
    except (OSError, subprocess.TimeoutExpired):
        return f"{cxx} (not found)"


def build_inputs() -> list[str]:
    """Everything the compiled library depends on, one line each: a change to any gives another build folder."""
    from torch.utils import cpp_extension

    return [
        f"source {hashlib.sha256(SOURCE.read_bytes()).hexdigest()}",
        f"flags {' '.join(CFLAGS)} | {' '.join(LDFLAGS)}",
        f"compiler {_compiler()}",
        f"torch {torch.__version__} {' '.join(cpp_extension.include_paths())}",  # also where its libs lie
        f"python {sys.version} {sysconfig.get_paths()['include']}",
        f"cpu {_cpu_signature()}",
    ]


def extension_name() -> str:
    key = "\n".join(build_inputs())
    return "mgpp_rasterize_cpu_" + hashlib.sha256(key.encode()).hexdigest()[:16]


def build_dir() -> Path:
    return cache_root() / "torch_extensions" / extension_name()


BUILD_LOCK = ".mgpp-build.lock"  # in build_dir(): held while a process builds or loads the library


def _load_locked(out: Path, verbose: bool) -> ModuleType:
    """Build (if needed) and load the library in ``out``, holding its lock; waits for another builder."""
    from torch.utils import cpp_extension

    def waiting(pid: str) -> None:
        log.warning(
            "mgpp.render: waiting for pid %s, which builds or loads the C++ rasterizer in %s", pid, out
        )

    with file_lock(out / BUILD_LOCK, on_wait=waiting):
        source = out / SOURCE.name  # the same path in every checkout: ninja sees one command line
        text = SOURCE.read_bytes()
        if not source.is_file() or source.read_bytes() != text:
            atomic_write(source, text)
        if not any(out.glob("*.so")):
            log.warning("mgpp.render: compiling the C++ CPU rasterizer once (~30 s) into %s", out)
        return cpp_extension.load(
            name=out.name,
            sources=[str(source)],
            extra_cflags=list(CFLAGS),  # copies: cpp_extension appends to the lists it gets
            extra_ldflags=list(LDFLAGS),
            build_directory=str(out),
            verbose=verbose,
        )


def load(verbose: bool = False) -> ModuleType:
    """The compiled extension, building it if needed. Raises RuntimeError (one line) if it cannot be built."""
    global _module, _error
    with _lock:
        if _module is not None:
            return _module
        if _error is not None:
            raise RuntimeError(_error)
        try:
            _module = _load_locked(build_dir(), verbose)
        except Exception as exc:  # compiler missing, ninja missing, compile error: all mean "no fast path"
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            errors = [ln for ln in lines if "error" in ln.lower() and "Error building extension" not in ln]
            reason = (errors or lines or [type(exc).__name__])[0][:300]
            _error = f"mgpp.render: cannot build the C++ CPU rasterizer ({type(exc).__name__}: {reason})"
            raise RuntimeError(_error) from exc
        return _module


_warned = False


def available() -> bool:
    """True if the extension loads (building it if needed). Warns once, clearly, when it cannot."""
    global _warned
    if os.environ.get("MGPP_RENDER_NO_CPP"):  # lets users (and tests) force the pure-PyTorch path
        return False
    try:
        load()
        return True
    except RuntimeError as exc:
        if not _warned:
            warnings.warn(
                f"{exc}; falling back to the slower pure-PyTorch rasterizer", RuntimeWarning, stacklevel=3
            )
            _warned = True
        return False


class _RasterizeToPixels(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, features, radii, depths, width, height, tile_size):  # noqa: ANN001
        ext = load()
        args = [t.contiguous() for t in (means2d, conics, opacities, features, radii, depths)]
        record = any(ctx.needs_input_grad[:4])  # the pair log is only for backward
        acc, t_final, *lists = ext.rasterize_forward(
            *args, width, height, tile_size, ALPHA_MIN, ALPHA_MAX, T_MIN, record, torch.get_num_threads()
        )  # lists: tile lists and the log of contributing pairs, reused by backward
        ctx.save_for_backward(*args, t_final, *lists)
        ctx.dims = (width, height, tile_size)
        return acc, t_final

    @staticmethod
    def backward(ctx, grad_acc, grad_t):  # noqa: ANN001
        *args, t_final, tile_offsets, tile_ids, tile_base, pairs, entry_off = ctx.saved_tensors
        width, height, tile_size = ctx.dims
        grad_acc = t_final.new_zeros(*t_final.shape, args[3].shape[-1]) if grad_acc is None else grad_acc
        grad_t = torch.zeros_like(t_final) if grad_t is None else grad_t
        g_means2d, g_conics, g_opac, g_feats = load().rasterize_backward(
            *args, t_final, grad_acc.contiguous(), grad_t.contiguous(), tile_offsets, tile_ids, tile_base,
            pairs, entry_off, width, height, tile_size, ALPHA_MIN, ALPHA_MAX, T_MIN, torch.get_num_threads(),
        )  # fmt: skip
        return g_means2d, g_conics, g_opac, g_feats, None, None, None, None, None


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, eps2d):  # noqa: ANN001
        args = [t.detach().contiguous() for t in (means, quats, scales, opacities, viewmats, Ks)]
        means2d, conics, depths, radii = load().project_forward(
            *args, width, height, near_plane, eps2d, ALPHA_MIN, EXTENT_MAX, FRUSTUM_SLACK, RADIUS_MAX,
            torch.get_num_threads(),
        )  # fmt: skip
        ctx.save_for_backward(args[0], args[1], args[2], args[4], args[5], radii)
        ctx.dims = (width, height, near_plane, eps2d)
        ctx.mark_non_differentiable(radii)
        return means2d, conics, depths, radii

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii):  # noqa: ANN001
        means, quats, scales, viewmats, Ks, radii = ctx.saved_tensors
        width, height, near_plane, eps2d = ctx.dims
        B, N = radii.shape[:2]
        zero = means.new_zeros
        g_means2d = zero(B, N, 2) if g_means2d is None else g_means2d.contiguous()
        g_conics = zero(B, N, 3) if g_conics is None else g_conics.contiguous()
        g_depths = zero(B, N) if g_depths is None else g_depths.contiguous()
        g_means, g_quats, g_scales = load().project_backward(
            means, quats, scales, viewmats, Ks, radii, g_means2d, g_conics, g_depths,
            width, height, near_plane, eps2d, FRUSTUM_SLACK, torch.get_num_threads(),
        )  # fmt: skip
        return g_means, g_quats, g_scales, None, None, None, None, None, None, None


def project(
    means: Tensor,  # [N, 3]
    quats: Tensor,  # [N, 4]
    scales: Tensor,  # [N, 3]
    opacities: Tensor,  # [N]
    viewmats: Tensor,  # [B, 4, 4]
    Ks: Tensor,  # [B, 3, 3]
    width: int,
    height: int,
    near_plane: float = 0.01,
    eps2d: float = EPS2D,
) -> Projected:
    """projection.project fused in C++ (no gradient to viewmats or Ks: callers use the PyTorch one then)."""
    means2d, conics, depths, radii = _Project.apply(
        means, quats, scales, opacities, viewmats, Ks, width, height, near_plane, eps2d
    )
    opac = opacities[None].expand(viewmats.shape[0], -1)
    return Projected(means2d=means2d, conics=conics, depths=depths, radii=radii, opacities=opac)


def rasterize_to_pixels(
    proj: Projected,
    features: Tensor,  # [B, N, K]
    width: int,
    height: int,
    tile_size: int = TILE_SIZE,
) -> tuple[Tensor, Tensor]:
    """Composite features front to back: (accumulated [B, H, W, K], final transmittance [B, H, W])."""
    return _RasterizeToPixels.apply(
        proj.means2d,
        proj.conics,
        proj.opacities,
        features,
        proj.radii,
        proj.depths.detach(),
        width,
        height,
        tile_size,
    )


def count_pairs(
    proj: Projected, features: Tensor, width: int, height: int, tile_size: int = TILE_SIZE
) -> dict:
    """Work counts: pixel-Gaussian pairs a tiled renderer evaluates, that overlap, and that contribute."""
    args = [
        t.detach().contiguous()
        for t in (proj.means2d, proj.conics, proj.opacities, features, proj.radii, proj.depths)
    ]
    tiles, overlap, contrib = load().count_pairs(*args, width, height, tile_size, ALPHA_MIN, ALPHA_MAX, T_MIN)
    return {"tile_pairs": tiles, "overlapping_pairs": overlap, "contributing_pairs": contrib}
