"""Build and load the fused CPU PointNet kernel (``csrc/pointnet_fused.cpp``) on first use.

Why a C++ kernel: PyTorch runs matmul, LayerNorm, ReLU and max-pool as separate passes over
(rows x channels) activations that do not fit in the cache, so on this 2-core CPU most of the PointNet
forward is memory traffic. The kernel runs all layers block by block in cache, which leaves mostly the
matmuls (fp32, or bf16 on AMX); ``benchmarks/bench_speed.py`` measures it against the PyTorch-ops path.

It is compiled with ``torch.utils.cpp_extension`` for the machine it runs on (``-march=native``; the
build directory name carries a hash of the source, the torch version and the CPU flags, so a cache shared
by different machines never serves a foreign binary). The first build takes a few tens of seconds
(``fused_kernel_build_seconds`` in speed_<cpu>.json) and is cached under ``$TORCH_EXTENSIONS_DIR`` (torch's
default: ``~/.cache/torch_extensions``). If the build fails, callers fall back to the PyTorch path, which
gives the same numbers to float rounding (tested); ``--policy.pointnet_impl=torch_ops`` chooses that
path outright. Only CPU tensors are ever passed here (``pointnet.backbone_path``).
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shutil
from pathlib import Path

import torch

log = logging.getLogger(__name__)

SOURCE = Path(__file__).parent / "csrc" / "pointnet_fused.cpp"
_state: dict[str, object] = {}


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return platform.processor()


def _march() -> str:
    """``-march`` for the build: the machine itself unless ``FM_IL_FUSED_MARCH`` names another target
    (e.g. ``x86-64-v3`` for a binary that also runs on CPUs without AVX-512; the tests build it so)."""
    return os.environ.get("FM_IL_FUSED_MARCH", "native")


def _build_name() -> str:
    h = hashlib.sha1()
    h.update(SOURCE.read_bytes())
    h.update(torch.__version__.encode())
    h.update(_cpu_flags().encode())
    h.update(_march().encode())
    return f"fm_il_pointnet_fused_{h.hexdigest()[:12]}"


def _put_ninja_on_path() -> None:
    """cpp_extension runs ``ninja`` from PATH; the ninja wheel (a dependency) may only be in the venv."""
    if shutil.which("ninja") is None:
        import ninja

        os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


def load_fused_kernel() -> bool:
    """Compile (once per machine and source version) and load the kernel; ``False`` if unavailable."""
    if "ok" in _state:
        return bool(_state["ok"])
    if platform.machine() not in ("x86_64", "AMD64"):
        _state["ok"] = False
        return False
    try:
        from torch.utils.cpp_extension import load

        _put_ninja_on_path()
        load(
            name=_build_name(),
            sources=[str(SOURCE)],
            extra_cflags=["-O3", f"-march={_march()}", "-fopenmp"],
            extra_ldflags=["-fopenmp"],  # the same libgomp.so.1 torch already loaded
            is_python_module=False,
            verbose=False,
        )
        _state["ok"] = hasattr(torch.ops.fm_il, "pointnet_max_forward")
    except Exception as exc:  # noqa: BLE001 - any build/load failure means: use the PyTorch path
        log.warning("fused PointNet kernel unavailable (%s); using the PyTorch path", exc)
        _state["ok"] = False
    return bool(_state["ok"])


def _kernel_params(params: list[torch.Tensor], bf16: bool, cache: dict | None) -> list[torch.Tensor]:
    """The kernel's weights: centred over output channels (so LayerNorm needs no mean pass) and, for bf16,
    packed for AMX (layers after the first, even Cin).

    ``cache`` keeps them with a copy of the weights they came from and reuses them only while the
    weights are equal to that copy. (A version-counter key is not enough: torch's fused optimizers and
    ``p.data`` writes change a parameter without bumping ``_version``.) The comparison reads the weights
    once, far cheaper than re-packing at batch 1.
    """
    out = []
    for i, p in enumerate(params):
        if i % 3 != 0:  # LayerNorm gain and shift
            out.append(p.detach().contiguous())
            continue
        w = p.detach()
        hit = cache.get(i) if cache is not None else None
        if hit is None or hit[0] != bf16 or not torch.equal(hit[1], w):  # equal: False on other shapes
            prepared = (w - w.mean(dim=-1, keepdim=True)).contiguous()
            if bf16 and i > 0 and w.shape[1] % 2 == 0:
                prepared = torch.ops.fm_il.pack_bf16_weight(prepared)
            hit = (bf16, w.clone(), prepared)
            if cache is not None:
                cache[i] = hit
        out.append(hit[2])
    return out


def bf16_supported() -> bool:
    """Whether this CPU has oneDNN's bf16 brgemm (AMX or AVX512-BF16)."""
    if "bf16" not in _state:
        _state["bf16"] = load_fused_kernel() and bool(torch.ops.fm_il.bf16_supported())
        if not _state["bf16"]:
            log.warning("bf16 PointNet matmuls are not available on this CPU; using float32")
    return bool(_state["bf16"])


def fused_pointnet_max_forward(
    points: torch.Tensor,
    params: list[torch.Tensor],
    bf16: bool = False,
    block_rows: int = 128,
    cache: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pooled features ``(F, B, out)`` and arg-max points ``(F, B, out)`` from the fused kernel.

    ``bf16``: layers after the first multiply in bfloat16 on AMX (float32 accumulation, LayerNorm and
    max in float32). The prepared weights are kept in ``cache`` until the weights change. Each cloud is
    split into enough segments that both cores have work even at batch 1.
    """
    if not load_fused_kernel():
        raise RuntimeError("the fused PointNet kernel is not available here (see the warning logged above)")
    n_frames, batch = points.shape[:2]
    segments = max(1, -(-2 * torch.get_num_threads() // (n_frames * batch)))
    params = _kernel_params(params, bf16 and bf16_supported(), cache)
    return torch.ops.fm_il.pointnet_max_forward(points.contiguous(), params, block_rows, segments, 1e-5, True)
