"""Policy compute speed (plain vs fast paths) and training-data speed (LeRobotDataset vs in-memory).

    .venv/bin/python -m benchmarks.bench_speed --dataset outputs/datasets/pick_object_100

Policies: training = forward + backward + Adam step on a preprocessed batch of ``--batch-size`` real
clouds (1200 points) from the dataset; inference = preprocessor + select_action + postprocessor at batch
1, ms per step. ``plain`` = the reference autograd PointNet (``--policy.pointnet_impl=reference``),
``fast`` = the default: the fused C++ forward kernel + backward through the max-pool winners only,
``torchops`` = the same fast path with PyTorch ops instead of the kernel (``torch_ops``), ``bf16`` = fast
with the kernel's bfloat16 (AMX) matmuls (``fast_bf16``). The
configurations are timed interleaved, round after round, and medians are reported, so the ratios compare
like with like. Data: samples/s of a shuffled DataLoader (batch 32, no workers) over each dataset class.
Compute efficiency: the floating-point work of one training step per sample (``train_gflop_per_sample``:
PyTorch's FlopCounterMode for every PyTorch op, plus the fused kernel's matmuls counted from the layer
shapes, since the counter cannot see inside a C++ op), the achieved GFLOP/s, and the same run's GFLOP/s
of large plain matmuls (4096^3 fp32 and bf16, and one PointNet layer's shape), so each configuration's
fraction of what this machine's matmul reaches is in the JSON. The CPU model is recorded with it: how much the
fused kernel gains over plain depends on the CPU (AVX-512 and AMX, or AVX2 only), so each model's ratios are
its own file's.
Writes benchmarks/results/speed_<cpu>.json (``common.cpu_slug`` of the CPU model): one file per CPU model,
since every number in it holds for that model only. On a CPU without bf16 matmuls (no AMX, no AVX512-BF16)
the ``bf16`` rows and the bf16 matmul are left out: ``fast_bf16`` runs the float32 kernel there.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

from benchmarks.common import cpu_model, cpu_slug, write_result
from fm_il.fast_dataset import InMemoryLeRobotDataset
from lerobot_policy_fm_il import POLICIES
from lerobot_policy_fm_il.backbones import MultiFramePointNet
from lerobot_policy_fm_il.backbones.fused import bf16_supported, load_fused_kernel
from lerobot_policy_fm_il.backbones.pointnet import backbone_path

FRAMES3 = ["base", "ee", "target"]
CONFIGS: dict[str, tuple[str, dict]] = {
    "plain_1frame": ("fm_pointnet", {"frame": "ee", "pointnet_impl": "reference"}),
    "plain_fm_ma_3frames": ("frameminer_ma", {"frames": FRAMES3, "pointnet_impl": "reference"}),
    "torchops_1frame": ("fm_pointnet", {"frame": "ee", "pointnet_impl": "torch_ops"}),
    "torchops_fm_ma_3frames": ("frameminer_ma", {"frames": FRAMES3, "pointnet_impl": "torch_ops"}),
    "fast_1frame": ("fm_pointnet", {"frame": "ee"}),
    "fast_fm_ma_3frames": ("frameminer_ma", {"frames": FRAMES3}),
    "bf16_1frame": ("fm_pointnet", {"frame": "ee", "pointnet_impl": "fast_bf16"}),
    "bf16_fm_ma_3frames": ("frameminer_ma", {"frames": FRAMES3, "pointnet_impl": "fast_bf16"}),
    "fast_fm_fc_3frames": ("frameminer_fc", {"frames": FRAMES3}),
    "fast_fm_tg_3frames": ("frameminer_tg", {"frames": FRAMES3}),
}


def is_bf16(name: str) -> bool:
    """Whether configuration ``name`` runs the kernel's bfloat16 matmuls."""
    return CONFIGS[name][1].get("pointnet_impl") == "fast_bf16"


def configs_to_run(asked: list[str] | None, bf16: bool) -> list[str]:
    """The configurations to time: ``asked``, else every one this CPU runs (the bf16 ones only where it has
    bf16 matmuls: elsewhere ``fast_bf16`` falls back to the float32 kernel, and its row would repeat ``fast``'s)."""
    if asked is None:
        return [name for name in CONFIGS if bf16 or not is_bf16(name)]
    if not bf16 and (without := [name for name in asked if is_bf16(name)]):
        raise ValueError(
            f"{without} need bf16 matmuls (AMX or AVX512-BF16), which this CPU ({cpu_model()}) lacks"
        )
    return asked


def kernel_build_seconds() -> float:
    """Seconds for a fresh build of the fused kernel (empty extension cache, in a subprocess)."""
    with tempfile.TemporaryDirectory() as cache:
        code = (
            "from lerobot_policy_fm_il.backbones.fused import load_fused_kernel; assert load_fused_kernel()"
        )
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                       env={**os.environ, "TORCH_EXTENSIONS_DIR": cache})  # fmt: skip
        return time.perf_counter() - t0


def build(name: str, ds: InMemoryLeRobotDataset):
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    policy_type, kw = CONFIGS[name]
    config_cls, policy_cls, make_processors = POLICIES[policy_type]
    feats = dataset_to_policy_features(ds.meta.features)
    cfg = config_cls(device="cpu", input_features={k: v for k, v in feats.items() if v.type is not FeatureType.ACTION},
                     output_features={"action": feats["action"]}, **kw)  # fmt: skip
    if hasattr(cfg, "set_dataset_feature_metadata"):
        cfg.set_dataset_feature_metadata(ds.meta.features)
    policy = policy_cls(cfg)
    pre, post = make_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre, post


def matmul_gflops(m: int, k: int, n: int, dtype: torch.dtype, iters: int = 5) -> float:
    """Median GFLOP/s of an (m x k) @ (k x n) matmul on this machine's threads."""
    a, b = torch.randn(m, k, dtype=dtype), torch.randn(k, n, dtype=dtype)
    a @ b  # warm-up
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * m * k * n / statistics.median(times) / 1e9


def kernel_forward_flops(policy, batch) -> float:
    """Matmul FLOPs of the PointNet forward passes that run inside the fused C++ kernel (0 elsewhere)."""
    total = 0.0
    for m in policy.modules():
        if isinstance(m, MultiFramePointNet) and backbone_path(m.impl, torch.device("cpu")).startswith(
            "fused"
        ):
            n_points = batch["observation.point_cloud"].shape[:2].numel()
            total += 2 * n_points * m.n_frames * sum(w.shape[1] * w.shape[2] for w in m.weights)
    return total


def train_step_flops(policy, opt, batch) -> float:
    """FLOPs of one training step (forward, backward, optimizer) on ``batch``."""
    from torch.utils.flop_counter import FlopCounterMode

    policy.train()
    with FlopCounterMode(display=False) as counter:
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return counter.get_total_flops() + kernel_forward_flops(policy, batch)


def time_train(policy, opt, batch, iters: int) -> float:
    policy.train()
    t0 = time.perf_counter()
    for _ in range(iters):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / iters


def time_infer(policy, pre, post, obs, iters: int) -> float:
    policy.eval()
    t0 = time.perf_counter()
    for _ in range(iters):
        post(policy.select_action(pre(dict(obs))))
    return (time.perf_counter() - t0) / iters


def data_speed(cls, args) -> float:
    ds = cls("fm_il/PickObject-v0", root=args.dataset)
    g = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=0, generator=g)
    n, t0 = 0, time.perf_counter()
    for i, b in enumerate(loader):
        n += len(b["action"])
        if i + 1 >= args.data_batches:
            break
    return n / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="outputs/datasets/pick_object_100")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--train-iters", type=int, default=4)
    p.add_argument("--infer-iters", type=int, default=20)
    p.add_argument("--data-batches", type=int, default=20)
    p.add_argument(
        "--configs",
        nargs="+",
        default=None,
        choices=list(CONFIGS),
        help="default: every configuration this CPU runs (the bf16 ones only with bf16 matmuls)",
    )
    p.add_argument("--no-sparse", action="store_true", help="skip the sparse-conv row (it runs on 1 thread)")
    args = p.parse_args()
    threads = torch.get_num_threads()
    fused = load_fused_kernel()  # build it (or load the cached build) before timing anything
    bf16 = bf16_supported()
    try:
        args.configs = configs_to_run(args.configs, bf16)
    except ValueError as e:
        p.error(str(e))
    build_s = kernel_build_seconds() if fused else None
    torch.manual_seed(0)
    t0 = time.perf_counter()
    ds = InMemoryLeRobotDataset("fm_il/PickObject-v0", root=args.dataset)
    load_s = time.perf_counter() - t0
    idx = torch.randperm(len(ds), generator=torch.Generator().manual_seed(0))[: args.batch_size].tolist()
    raw = torch.utils.data.default_collate([ds[i] for i in idx])
    obs = {k: v[:1] for k, v in raw.items() if k.startswith("observation.")}

    setups = {}
    for name in args.configs:
        policy, pre, post = build(name, ds)
        setups[name] = (policy, pre, post, torch.optim.Adam(policy.parameters(), lr=1e-4), pre(dict(raw)))
    flops = {
        n: train_step_flops(pol, opt, batch) / args.batch_size
        for n, (pol, _, _, opt, batch) in setups.items()
    }
    train_s = {n: [] for n in setups}
    infer_s = {n: [] for n in setups}
    for policy, pre, post, opt, batch in setups.values():  # warm-up
        time_train(policy, opt, batch, 1)
        time_infer(policy, pre, post, obs, 2)
    for _ in range(args.rounds):
        for name, (policy, pre, post, opt, batch) in setups.items():
            train_s[name].append(time_train(policy, opt, batch, args.train_iters))
            infer_s[name].append(time_infer(policy, pre, post, obs, args.infer_iters))
    results = {
        name: {
            "policy": CONFIGS[name][0], **CONFIGS[name][1],
            "train_samples_per_second": args.batch_size / statistics.median(train_s[name]),
            "inference_ms_per_step_batch1": 1000 * statistics.median(infer_s[name]),
            "train_gflop_per_sample": flops[name] / 1e9,
            "train_gflops_achieved": flops[name] * args.batch_size / statistics.median(train_s[name]) / 1e9,
        }
        for name in setups
    }  # fmt: skip
    # The machine's matmul speed, measured in this run: what the achieved GFLOP/s are a fraction of.
    n_rows = args.batch_size * ds.meta.features["observation.point_cloud"]["shape"][0]
    matmul = {"fp32_4096": matmul_gflops(4096, 4096, 4096, torch.float32),
              f"fp32_pointnet_layer_{n_rows}x128x300": matmul_gflops(n_rows, 128, 300, torch.float32)}  # fmt: skip
    if bf16:  # the reference of the bf16 rows only (without AMX torch's bf16 matmul is far slower than fp32)
        matmul["bf16_4096"] = matmul_gflops(4096, 4096, 4096, torch.bfloat16)
    for name, res in results.items():
        ref = matmul["bf16_4096"] if is_bf16(name) else matmul["fp32_4096"]
        res["fraction_of_large_matmul"] = res["train_gflops_achieved"] / ref

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = {"lerobot_dataset_samples_per_second": data_speed(LeRobotDataset, args),
            "in_memory_samples_per_second": data_speed(InMemoryLeRobotDataset, args),
            "in_memory_load_seconds": load_s, "frames": len(ds)}  # fmt: skip
    data["in_memory_speedup"] = (
        data["in_memory_samples_per_second"] / data["lerobot_dataset_samples_per_second"]
    )
    if not args.no_sparse:
        # Last and alone: building a sparse backbone sets torch to one thread (spconv's CPU kernels race).
        name = "sparse_conv_1frame"
        CONFIGS[name] = ("fm_pointnet", {"frame": "ee", "backbone": "sparse_conv"})
        policy, pre, post = build(name, ds)
        opt = torch.optim.Adam(policy.parameters(), lr=1e-4)
        batch = pre(dict(raw))
        time_train(policy, opt, batch, 1)
        train = [time_train(policy, opt, batch, 1) for _ in range(3)]
        infer = [time_infer(policy, pre, post, obs, 3) for _ in range(3)]
        results[name] = {"policy": "fm_pointnet", "frame": "ee", "backbone": "sparse_conv", "threads": 1,
                         "train_samples_per_second": args.batch_size / statistics.median(train),
                         "inference_ms_per_step_batch1": 1000 * statistics.median(infer)}  # fmt: skip

    def ratio(a, b, key="train_samples_per_second"):
        return results[a][key] / results[b][key] if a in results and b in results else None

    write_result(f"speed_{cpu_slug(cpu_model())}", {
        "n_points": ds.meta.features["observation.point_cloud"]["shape"][0], "batch_size": args.batch_size,
        "threads": threads, "rounds": args.rounds, "fused_kernel": fused, "fused_kernel_build_seconds": build_s,
        "bf16_supported": bf16,
        "configs": results, "matmul_gflops": matmul, "data": data,
        "ratios": {
            "fm_ma_3frames_train_speedup_fast_vs_plain": ratio("fast_fm_ma_3frames", "plain_fm_ma_3frames"),
            "fm_ma_3frames_train_speedup_bf16_vs_plain": ratio("bf16_fm_ma_3frames", "plain_fm_ma_3frames"),
            "fm_ma_3frames_train_speedup_torchops_vs_plain": ratio("torchops_fm_ma_3frames", "plain_fm_ma_3frames"),
            "fm_ma_3frames_train_speedup_fused_vs_torchops": ratio("fast_fm_ma_3frames", "torchops_fm_ma_3frames"),
            "fm_ma_3frames_cost_vs_1frame_bf16": ratio("bf16_1frame", "bf16_fm_ma_3frames"),
            "fm_ma_3frames_cost_vs_1frame_fast": ratio("fast_1frame", "fast_fm_ma_3frames"),
            "fm_ma_3frames_cost_vs_1frame_plain": ratio("plain_1frame", "plain_fm_ma_3frames"),
            "fm_ma_3frames_fast_cost_vs_1frame_plain": ratio("plain_1frame", "fast_fm_ma_3frames"),
            "fm_ma_3frames_inference_speedup_fast_vs_plain": ratio(
                "plain_fm_ma_3frames", "fast_fm_ma_3frames", "inference_ms_per_step_batch1"),
            "fm_ma_3frames_inference_speedup_bf16_vs_plain": ratio(
                "plain_fm_ma_3frames", "bf16_fm_ma_3frames", "inference_ms_per_step_batch1"),
        },
    })  # fmt: skip


if __name__ == "__main__":
    main()
