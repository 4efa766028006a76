"""The PyTorch side of `experiments.benchmarks.ops`: numpy and torch only (no jax), so a
Python that has torch but not bevjax (e.g. the reference venv of ../shared/reference) runs
it as a child:

  python experiments/benchmarks/torch_ops.py '{"shape": [2, 2500, 8, 32, 4, [[50, 50]]],
                                               "reps": 5}'        # prints one JSON line

`torch_msda` is multi-scale deformable attention as the official PyTorch fallback
computes it (`multi_scale_deformable_attn_pytorch` of mmcv, rewritten here from its
semantics): per level, `F.grid_sample` (bilinear, zero padding, align_corners=False) of
value [bs*heads, dh, H, W] at grid 2*loc-1, then the attention-weighted sum over levels
and points. `numpy_inputs` makes the inputs both sides time (the same seed and layout).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np


def numpy_inputs(spec) -> tuple[tuple[tuple[int, int], ...], list[np.ndarray]]:
    """spec (batch, queries, heads, dh, points, level shapes) -> (shapes, [value
    [bs, S, heads, dh], locations [bs, nq, heads, L, P, 2], weights [bs, nq, heads, L, P],
    cotangent [bs, nq, heads*dh]]) float64, seed 0."""
    batch, queries, heads, dh, points, shapes = spec
    shapes = tuple((int(h), int(w)) for h, w in shapes)
    rng = np.random.default_rng(0)
    total = sum(h * w for h, w in shapes)
    levels = len(shapes)
    value = rng.normal(size=(batch, total, heads, dh)).astype(np.float32)
    # Locations slightly beyond [0, 1] so the zero-padding path is exercised too.
    locations = rng.uniform(-0.05, 1.05, (batch, queries, heads, levels, points, 2))
    weights = rng.uniform(size=(batch, queries, heads, levels, points))
    weights = weights / weights.sum(axis=(-2, -1), keepdims=True)
    cotangent = rng.normal(size=(batch, queries, heads * dh))
    return shapes, [value, locations, weights, cotangent]


def torch_msda(value, shapes, locations, weights):
    """value [bs, S, heads, dh], locations [bs, nq, heads, L, P, 2] (x, y in [0, 1]),
    weights [bs, nq, heads, L, P] -> [bs, nq, heads*dh] (torch tensors)."""
    import torch
    import torch.nn.functional as F

    bs, _, heads, dh = value.shape
    _, nq, _, levels, points, _ = locations.shape
    per_level = value.split([h * w for h, w in shapes], dim=1)
    grids = 2 * locations - 1
    sampled = []
    for level, (h, w) in enumerate(shapes):
        # [bs, h*w, heads, dh] -> [bs*heads, dh, h, w]
        v = per_level[level].flatten(2).transpose(1, 2).reshape(bs * heads, dh, h, w)
        # [bs, nq, heads, P, 2] -> [bs*heads, nq, P, 2]
        g = grids[:, :, :, level].transpose(1, 2).flatten(0, 1)
        sampled.append(
            F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)
        )  # [bs*heads, dh, nq, P]
    w = weights.transpose(1, 2).reshape(bs * heads, 1, nq, levels * points)
    out = (torch.stack(sampled, dim=-2).flatten(-2) * w).sum(-1)  # [bs*heads, dh, nq]
    return out.view(bs, heads * dh, nq).transpose(1, 2).contiguous()


def time_torch(spec, reps: int, threads: int | None = None) -> dict[str, float]:
    """{'fwd_ms', 'fwd_bwd_ms'}: fastest of `reps` after a warm-up, float32 on the CPU;
    fwd+bwd = forward, then backward of <output, cotangent> to value, locations and
    weights (as the JAX side)."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    shapes, arrays = numpy_inputs(spec)
    value, locations, weights, cotangent = (torch.tensor(a, dtype=torch.float32) for a in arrays)

    def forward():
        with torch.no_grad():
            return torch_msda(value, shapes, locations, weights)

    leaves = [x.clone().requires_grad_(True) for x in (value, locations, weights)]

    def forward_backward():
        for leaf in leaves:
            leaf.grad = None
        out = torch_msda(leaves[0], shapes, leaves[1], leaves[2])
        out.backward(cotangent)
        return [leaf.grad for leaf in leaves]

    result = {"threads": torch.get_num_threads(), "torch": torch.__version__}
    for name, fn in (("fwd_ms", forward), ("fwd_bwd_ms", forward_backward)):
        fn()  # warm-up
        times = []
        for _ in range(reps):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        result[name] = 1e3 * min(times)
    return result


if __name__ == "__main__":
    request = json.loads(sys.argv[1])
    print(json.dumps(time_torch(request["shape"], request["reps"], request.get("threads"))))
