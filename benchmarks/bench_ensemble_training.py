"""Item 2: training a K = 5 return ensemble, member-batched against five separate models.

Both sides see the same data and steps: the same windows per step, each member its own
bootstrap mask (probability 0.6, as ``stage_returns``), the same loss (Gaussian NLL), AdamW
(``make_optimizer``), gradient clipping and warm-up-free learning rate. Member-batched: one
``ReturnTransformer`` with K = 5 (every layer one batched matmul over members). Separate: five
K = 1 models trained one after another. Samples/s counts member-windows (K x batch per step).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from common import parser, report, set_threads, synthetic_dataset, write_result
from unrest.config import GPTConfig, TrainConfig
from unrest.data.windows import pack
from unrest.engine.trainer import make_optimizer
from unrest.methods.batches import random_windows, window_tensors
from unrest.models.return_model import ReturnModelSpec, ReturnTransformer

K = 5


def batches(packed: Any, steps: int, batch: int, context: int) -> list[dict[str, torch.Tensor]]:
    rng = np.random.default_rng(0)
    targets = packed.returns(0.95).astype(np.float32)
    out = []
    for _ in range(steps):
        w = random_windows(packed, rng, batch, context)
        b = window_tensors(packed, w, torch.device("cpu"))
        b["targets"] = torch.from_numpy(targets[w.index])
        member = torch.from_numpy((rng.random((K, batch)) < 0.6).astype(np.float32))
        b["weights"] = member[:, :, None] * b["mask"][None]  # [K, B, L]
        out.append(b)
    return out


def train(
    model: ReturnTransformer, data: list[dict[str, torch.Tensor]], member: int | None
) -> float:
    """Wall seconds to train ``model`` on ``data``; ``member`` picks one member's weights."""
    opt = make_optimizer(model, TrainConfig())
    model.train()
    t0 = time.perf_counter()
    for b in data:
        weights = b["weights"] if member is None else b["weights"][member : member + 1]
        loss = model.loss(b["states"], b["actions"], b["targets"], weights)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 0.25)
        opt.step()
    return time.perf_counter() - t0


def main() -> None:
    p = parser(__doc__ or "")
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--context", type=int, default=10)
    args = p.parse_args()
    gpt = GPTConfig()
    if args.quick:
        args.steps, args.batch, gpt = 6, 64, GPTConfig(n_layer=2, n_head=4, n_embd=64)
    threads = set_threads(args.threads)
    packed = pack(synthetic_dataset(20_000))
    data = batches(packed, args.steps + 1, args.batch, args.context)

    def spec(k: int) -> ReturnModelSpec:
        return ReturnModelSpec(
            obs_dim=37, act_dim=2, context=args.context, read_at="state", n_members=k, gpt=gpt
        )

    torch.manual_seed(0)
    ensemble = ReturnTransformer(spec(K))
    singles = [ReturnTransformer(spec(1)) for _ in range(K)]
    # warm-up step for each (allocator, kernels), then the timed steps
    train(ensemble, data[:1], None)
    for i, m in enumerate(singles):
        train(m, data[:1], i)
    # alternate the two sides in halves so that a change of machine load hits both alike
    half = max(1, args.steps // 2)
    parts = [data[1 : 1 + half], data[1 + half :]]
    batched_s = separate_s = 0.0
    for part in parts:
        if not part:
            continue
        batched_s += train(ensemble, part, None)
        separate_s += sum(train(m, part, i) for i, m in enumerate(singles))
    samples = K * args.batch * args.steps
    batched_rate, separate_rate = samples / batched_s, samples / separate_s
    ratio = batched_rate / separate_rate
    print(f"member-batched K={K}: {batched_rate:.1f} member-windows/s ({batched_s:.1f} s)")
    print(f"five separate models: {separate_rate:.1f} member-windows/s ({separate_s:.1f} s)")
    report("member-batched / separate", ratio, ">= 3x", ratio >= 3)
    write_result(
        "ensemble_training" + ("_quick" if args.quick else ""),
        {
            "model": {"n_layer": gpt.n_layer, "n_head": gpt.n_head, "n_embd": gpt.n_embd},
            "ensemble_size": K,
            "batch": args.batch,
            "context": args.context,
            "steps": args.steps,
            "threads": threads,
            "batched_samples_per_s": batched_rate,
            "separate_samples_per_s": separate_rate,
            "batched_seconds": batched_s,
            "separate_seconds": separate_s,
            "ratio": ratio,
            "target": ">= 3x",
            "met": ratio >= 3,
        },
        args.out,
    )


if __name__ == "__main__":
    main()
