#!/usr/bin/env python3
"""Pieces of the Hybrid-MASAC update at batch 1024, timed alone in PyTorch (the same libtorch
2.13 the learner links, from .venv), beside one large product as the CPU's reference rate, to
show how fast the update's products run on their own (issue 34, target 2). Not the learner: a
replica of its shapes.

    .venv/bin/python scripts/update_microbench.py [--json OUT]

Shapes: N = 6 agents, K = 2 options, B = 1024, features E = 32, attention A = 16, hidden 64.
Each piece runs forward and backward with a random output gradient (a `.sum().backward()`
would hand the products an expanded gradient of stride 0, which sends libtorch's `bmm` down a
per-sample loop and is not what the update sees). Medians of 9 repeats of 30 calls, 2 threads.
"""

import argparse
import json
import statistics
import time

import torch

N, K, B, E, A, H = 6, 2, 1024, 32, 16, 64


def median_ms(f, reps=30, repeats=9):
    for _ in range(5):
        f()
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(reps):
            f()
        runs.append((time.perf_counter() - t) / reps * 1e3)
    return statistics.median(runs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)

    # The attention of nets.rs (Critic::attend), both einsums, for K own options.
    g_own = torch.randn(N, K, B, E, requires_grad=True)
    g_oth = torch.randn(N, B, E, requires_grad=True)
    w_k = torch.randn(E, A, requires_grad=True)
    w_q = torch.randn(E, A, requires_grad=True)
    mask = torch.eye(N).view(N, 1, 1, N) * -1e9
    g_v = torch.randn(N, K, B, E)

    def attend():
        query = g_own @ w_k
        key = g_oth @ w_q
        beta = torch.einsum("ikba,jba->ikbj", query, key) / A**0.5
        alpha = (beta + mask).softmax(-1)
        return torch.einsum("ikbj,jbe->ikbe", alpha, g_oth)

    # Two per-agent hidden layers of width 64 (the policy's l2 and the critic's f1 are of this
    # size), as MultiLinear does them: baddbmm, ReLU, over K B rows.
    x = torch.randn(N, K * B, H, requires_grad=True)
    w1 = torch.randn(N, H, H, requires_grad=True)
    w2 = torch.randn(N, H, H, requires_grad=True)
    b1 = torch.randn(N, 1, H, requires_grad=True)
    b2 = torch.randn(N, 1, H, requires_grad=True)
    g_x = torch.randn(N, K * B, H)

    def layers():
        return torch.baddbmm(b2, torch.baddbmm(b1, x, w1).relu(), w2).relu()

    # The attention's key product alone: [N K B, E] x [E, A], a skinny product.
    flat = torch.randn(N * K * B, E, requires_grad=True)
    g_flat = torch.randn(N * K * B, A)

    # The reference: one large product, what MKL reaches on this CPU when a call is big.
    big_a = torch.randn(2048, 2048)
    big_b = torch.randn(2048, 2048)

    pieces = {
        "reference: one product 2048 x 2048 x 2048, forward": (
            lambda: big_a @ big_b,
            2048**3 * 2,
        ),
        "attention (K=2) forward": (attend, None),
        "attention (K=2) forward and backward": (lambda: attend().backward(g_v), None),
        "two 64-wide layers over K B rows, forward and backward": (
            lambda: layers().backward(g_x),
            3 * 2 * (N * K * B * H * H * 2),
        ),
        "skinny product [12288, 32] x [32, 16], forward and backward": (
            lambda: (flat @ w_k).backward(g_flat),
            3 * (N * K * B * E * A * 2),
        ),
    }
    out = {"torch": torch.__version__, "threads": torch.get_num_threads(), "pieces": {}}
    for name, (f, flops) in pieces.items():
        ms = median_ms(f)
        row = {"median_ms": round(ms, 3)}
        if flops:
            row["gflops_per_s"] = round(flops / ms / 1e6, 1)
        out["pieces"][name] = row
        print(f"{name}: {ms:.2f} ms" + (f", {row['gflops_per_s']} GFLOP/s" if flops else ""))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
            fh.write("\n")


if __name__ == "__main__":
    main()
