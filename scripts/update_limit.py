#!/usr/bin/env python3
"""The Hybrid-MASAC update's floating-point work and this machine's product rate: the limit
that issue 45 measures the update against.

    .venv/bin/python scripts/update_limit.py [--json OUT] [--threads 2] [--batch 1024]
        [--learner-bench target/release/deps/learner-HASH]

A replica of `agents/src/sac.rs::Learner::update` and `agents/src/nets.rs` (the same
networks, the same operations in the same order, the flat Adam of `agents/src/adam.rs`) in
eager PyTorch on the same libtorch the learner links (from .venv). It is a measuring
instrument, not the model: nothing trains with it. It gives

- `flops`: every product's floating-point work in one update (forward and backward of the
  policy, both critics, both target critics and the target policy), counted by PyTorch's
  `FlopCounterMode` (2 flops a multiply-add; elementwise work is not counted, a few percent);
- `product_rate`: this machine's sustained rate on one large product (2048^3, the median of
  repeats), the rate the update's products could at best reach;
- `limit_ms = flops / product_rate` and the eager update's median time, so the learner's own
  time (from `cargo bench -p hexgait-agents --bench learner`, run in the same sitting) can be
  set against both;
- `ops`: the eager update's operators by self CPU time (torch.profiler), the table that says
  where time goes besides the products.

Shapes are the learner bench's (`agents/benches/learner.rs`): N = 6 agents, observations of 29,
options K = 2 of 3 and 5 continuous numbers, hidden 64, features 32, attention 16.
"""

import argparse
import json
import math
import os
import re
import statistics
import subprocess
import sys
import time

import torch

N, OBS, DIMS, H, E, A = 6, 29, (3, 5), 64, 32, 16
K, C = len(DIMS), sum(DIMS)
GAMMA, TAU, SLOW_TAU, LR, CLIP = 0.95, 1e-2, 1e-3, 3e-3, 10.0
H_D, H_C, INIT_ALPHA = 0.25, -0.25, 0.1
LOG_STD = (-5.0, 2.0)


def option_mask():
    m = torch.zeros(C, K)
    start = 0
    for k, d in enumerate(DIMS):
        m[start : start + d, k] = 1.0
        start += d
    return m


class MultiLinear:
    def __init__(self, n, i, o):
        bound = 1.0 / math.sqrt(i)
        self.w = torch.empty(n, i, o).uniform_(-bound, bound).requires_grad_()
        self.b = torch.empty(n, 1, o).uniform_(-bound, bound).requires_grad_()

    def params(self):
        return [self.w, self.b]

    def __call__(self, x):
        if x.dim() == 3:
            return torch.baddbmm(self.b, x, self.w)
        return x @ self.w + self.b


class Policy:
    def __init__(self):
        self.l1, self.l2 = MultiLinear(N, OBS, H), MultiLinear(N, H, H)
        self.logits, self.mean = MultiLinear(N, H, K), MultiLinear(N, H, C)
        self.log_std = MultiLinear(N, H, C)

    def params(self):
        return [p for l in (self.l1, self.l2, self.logits, self.mean, self.log_std) for p in l.params()]

    def __call__(self, obs):
        h = self.l2(self.l1(obs).relu()).relu()
        return self.logits(h), self.mean(h), self.log_std(h).clamp(*LOG_STD)


def squashed_log_prob(u, mean, log_std):
    z = (u - mean) / log_std.exp()
    gauss = z.square() * -0.5 - log_std - 0.5 * math.log(2 * math.pi)
    correction = (-u - torch.nn.functional.softplus(u * -2.0) + math.log(2)) * 2.0
    return gauss - correction


def sample(out, mask):
    logits, mean, log_std = out
    log_probs = logits.log_softmax(-1)
    probs = log_probs.exp()
    u = mean + log_std.exp() * torch.randn_like(mean)
    action = u.tanh()
    log_prob_c = squashed_log_prob(u, mean, log_std) @ mask
    n, b, k = probs.shape
    option = probs.detach().view(-1, k).multinomial(1, True).view(n, b)
    return probs, log_probs, option, action, log_prob_c


class Critic:
    def __init__(self, rows):
        bound = 1.0 / math.sqrt(E)
        self.g = MultiLinear(N, OBS + K + C, E)
        self.w_k = torch.empty(E, A).uniform_(-bound, bound).requires_grad_()
        self.w_q = torch.empty(E, A).uniform_(-bound, bound).requires_grad_()
        self.f1, self.f2 = MultiLinear(N, 2 * E, H), MultiLinear(N, H, 1)
        self.rows = rows  # [K, C]

    def params(self):
        return self.g.params() + [self.w_k, self.w_q] + self.f1.params() + self.f2.params()

    def encode_taken(self, obs, action, option):
        onehot = torch.nn.functional.one_hot(option, K).float()
        action = action * (onehot @ self.rows)
        return self.g(torch.cat([obs, onehot, action], -1)).relu()

    def attend(self, g_own, g_other):
        query = g_own @ self.w_k
        key = g_other @ self.w_q
        beta = torch.einsum("ikba,jba->ikbj", query, key) / math.sqrt(A)
        self_mask = torch.eye(N).view(N, 1, 1, N) * -1e9
        alpha = (beta + self_mask).softmax(-1)
        return torch.einsum("ikbj,jbe->ikbe", alpha, g_other)

    def head(self, g_own, v):
        _, k, b, _ = g_own.shape
        h = torch.cat([g_own, v], -1).view(N, k * b, 2 * E)
        return self.f2(self.f1(h).relu())

    def forward(self, obs, own, others, others_option):
        b = obs.shape[1]
        eye = torch.eye(K)
        own_k = own.unsqueeze(1) * self.rows.view(1, K, 1, C)
        own_in = torch.cat(
            [
                obs.unsqueeze(1).expand(N, K, b, OBS),
                eye.view(1, K, 1, K).expand(N, K, b, K),
                own_k,
            ],
            -1,
        ).reshape(N, K * b, -1)
        g_own = self.g(own_in).relu().view(N, K, b, E)
        g_other = self.encode_taken(obs, others, others_option)
        v = self.attend(g_own, g_other)
        return self.head(g_own, v).view(N, K, b).permute(0, 2, 1)

    def forward_taken(self, obs, action, option):
        b = obs.shape[1]
        g = self.encode_taken(obs, action, option)
        g_own = g.view(N, 1, b, E)
        return self.head(g_own, self.attend(g_own, g)).view(N, b)


class Adam:
    """The flat Adam of agents/src/adam.rs: parameters as views of one buffer."""

    def __init__(self, params):
        self.params = params
        with torch.no_grad():
            self.flat = torch.cat([p.detach().reshape(-1) for p in params])
            off = 0
            for p in params:
                p.data = self.flat[off : off + p.numel()].view(p.shape)
                off += p.numel()
        self.m, self.v, self.steps = torch.zeros_like(self.flat), torch.zeros_like(self.flat), 0

    def zero_grad(self):
        for p in self.params:
            if p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self, clip):
        g = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in self.params])
        if clip:
            norm = g.square().sum().sqrt()
            g *= ((norm + 1e-12).reciprocal() * clip).clamp_max(1.0)
        self.steps += 1
        c1, c2 = 1 - 0.9**self.steps, 1 - 0.999**self.steps
        self.m.lerp_(g, 0.1)
        self.v.mul_(0.999).addcmul_(g, g * 0.001)
        denom = self.v.sqrt().div_(math.sqrt(c2)).add_(1e-8)
        self.flat.addcdiv_(self.m * (-LR / c1), denom)


class Learner:
    def __init__(self):
        mask = option_mask()
        self.mask, rows = mask, mask.t().contiguous()
        self.policy, self.target_policy, self.slow = Policy(), Policy(), Policy()
        self.critics = [Critic(rows), Critic(rows)]
        self.targets = [Critic(rows), Critic(rows)]
        self.log_ad = torch.full((N,), math.log(INIT_ALPHA), requires_grad=True)
        self.log_ac = torch.full((N,), math.log(INIT_ALPHA), requires_grad=True)
        self.opt_p = Adam(self.policy.params())
        self.critic_params = [p for c in self.critics for p in c.params()]
        self.opt_c = Adam(self.critic_params)
        self.opt_a = Adam([self.log_ad, self.log_ac])
        with torch.no_grad():
            self.tp_flat = torch.cat([p.detach().reshape(-1) for p in self.policy.params()])
            self.tc_flat = torch.cat([p.detach().reshape(-1) for p in self.critic_params])
            self.slow_flat = self.tp_flat.clone()
            for flat, params in (
                (self.tp_flat, self.target_policy.params()),
                (self.tc_flat, [p for c in self.targets for p in c.params()]),
                (self.slow_flat, self.slow.params()),
            ):
                off = 0
                for p in params:
                    p.requires_grad_(False)
                    p.data = flat[off : off + p.numel()].view(p.shape)
                    off += p.numel()

    @staticmethod
    def q_min(critics, obs, own, others, opt):
        q = critics[0].forward(obs, own, others, opt)
        for c in critics[1:]:
            q = q.minimum(c.forward(obs, own, others, opt))
        return q

    def update(self, obs, action, option, reward, next_obs, terminal):
        bs = obs.shape[1]
        ad = self.log_ad.exp().view(N, 1, 1)
        ac = self.log_ac.exp().view(N, 1, 1)
        ad_c, ac_c = ad.detach(), ac.detach()
        with torch.no_grad():
            probs, log_probs, opt, act, lpc = sample(self.target_policy(next_obs), self.mask)
            q = self.q_min(self.targets, next_obs, act, act, opt)
            v = (probs * (q - ad_c * log_probs - ac_c * lpc)).sum(-1)
            not_done = (torch.ones_like(terminal) - terminal).view(1, bs)
            y = reward + v * not_done * GAMMA
        critic_loss = torch.zeros(())
        for c in self.critics:
            q = c.forward_taken(obs, action, option)
            q_taken = q.mean().detach()
            critic_loss = critic_loss + ((q - y).square() * 0.5).mean(1).sum()
        critic_value = critic_loss.item()
        self.opt_c.zero_grad()
        critic_loss.backward()
        self.opt_c.step(CLIP)
        probs, log_probs, opt, act, lpc = sample(self.policy(obs), self.mask)
        for p in self.critic_params:
            p.requires_grad_(False)
        q = self.q_min(self.critics, obs, act, act.detach(), opt)
        policy_loss = (probs * (ad_c * log_probs + ac_c * lpc - q)).sum(-1).mean(1).sum()
        self.opt_p.zero_grad()
        policy_loss.backward()
        for p in self.critic_params:
            p.requires_grad_(True)
        self.opt_p.step(CLIP)
        probs, logp_d, logp_c = probs.detach(), log_probs.detach(), lpc.detach()
        term_d = (probs * (logp_d + H_D)).sum(-1).mean(1)
        term_c = (probs * (logp_c + H_C)).sum(-1).mean(1)
        alpha_loss = -(self.log_ac.exp() * term_c).sum() - (self.log_ad.exp() * term_d).sum()
        self.opt_a.zero_grad()
        alpha_loss.backward()
        self.opt_a.step(None)
        with torch.no_grad():
            self.tp_flat.lerp_(self.opt_p.flat, TAU)
            self.tc_flat.lerp_(self.opt_c.flat, TAU)
            self.slow_flat.lerp_(self.opt_p.flat, SLOW_TAU)
        ent_d = -(probs * logp_d).sum(-1).mean()
        ent_c = -(probs * logp_c).sum(-1).mean()
        host = torch.cat(
            [
                torch.stack([policy_loss.detach(), ent_d, ent_c, q_taken]).double(),
                torch.cat([self.log_ad.detach(), self.log_ac.detach()]).exp().double(),
            ]
        ).tolist()
        return critic_value, host


def batch(b, gen):
    return (
        torch.rand(N, b, OBS, generator=gen) * 2 - 1,
        torch.rand(N, b, C, generator=gen) * 2 - 1,
        torch.randint(0, K, (N, b), generator=gen),
        torch.rand(N, b, generator=gen) * 2 - 1,
        torch.rand(N, b, OBS, generator=gen) * 2 - 1,
        torch.zeros(b),
    )


def median_ms(f, reps, repeats):
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(reps):
            f()
        runs.append((time.perf_counter() - t) / reps * 1e3)
    return statistics.median(runs), runs


def cpu_model():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def learner_bench(binary, limit_ms, eager_ms, bench="update_batch_1024"):
    """The learner's own update at batch 1 024: criterion's interval of `binary`'s
    hybrid-masac/`bench`, with glibc's allocator set as scripts/run.sh sets it."""
    env = dict(os.environ, HEXGAIT_BENCH_METHODS="hybrid-masac")
    env.setdefault("MALLOC_MMAP_THRESHOLD_", "33554432")
    env.setdefault("MALLOC_TRIM_THRESHOLD_", "268435456")
    cmd = [binary, "--bench", f"hybrid-masac/{bench}$", "--warm-up-time", "2",
           "--measurement-time", "10", "--noplot"]
    text = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    m = re.search(r"time:\s+\[([\d.]+) (\w+) ([\d.]+) (\w+) ([\d.]+) (\w+)\]", text)
    if not m:
        raise SystemExit(f"no criterion time in the output of {binary}:\n{text}")
    scale = {"ms": 1.0, "s": 1e3, "µs": 1e-3, "us": 1e-3}
    low, est, high = (float(m.group(i)) * scale[m.group(i + 1)] for i in (1, 3, 5))
    return {
        "command": " ".join(cmd),
        "criterion_ms": {"low": low, "estimate": est, "high": high},
        "ratio_to_limit": round(est / limit_ms, 2),
        "ratio_to_eager": round(est / eager_ms, 3),
    }


def main():
    # glibc's allocator as scripts/run.sh sets it for the learner (docs/decisions.md), so the
    # replica's freed tensors are not page faults the learner does not have.
    if "MALLOC_MMAP_THRESHOLD_" not in os.environ:
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="33554432", MALLOC_TRIM_THRESHOLD_="268435456")
        os.execve(sys.executable, [sys.executable] + sys.argv, env)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=9, help="medians of this many timed runs")
    ap.add_argument(
        "--learner-bench",
        metavar="BIN",
        help="the learner bench binary (cargo bench -p hexgait-agents --bench learner --no-run"
        " names it): its hybrid-masac/update_batch_1024 median is taken in the same sitting",
    )
    ap.add_argument(
        "--learner-benches",
        default="update_batch_1024",
        help="comma list of the benches of --learner-bench to time (update_batch_1024_cpu_kernels:"
        " the CPU path)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    learner = Learner()
    batches = [batch(args.batch, gen) for _ in range(8)]

    from torch.utils.flop_counter import FlopCounterMode

    for b in batches[:3]:
        learner.update(*b)
    counter = FlopCounterMode(display=False)
    with counter:
        learner.update(*batches[0])
    flops = counter.get_total_flops()
    by_op = {str(k): v for k, v in counter.get_flop_counts()["Global"].items()}

    big_a, big_b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    for _ in range(3):
        big_a @ big_b
    product_ms, _ = median_ms(lambda: big_a @ big_b, 5, args.repeats)
    rate = 2 * 2048**3 / (product_ms / 1e3)

    i = [0]

    def one():
        learner.update(*batches[i[0] % len(batches)])
        i[0] += 1

    for _ in range(5):
        one()
    update_ms, runs = median_ms(one, 10, args.repeats)
    limit_ms = flops / rate * 1e3

    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(10):
            one()
    total_self = sum(e.self_cpu_time_total for e in prof.key_averages())
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    op_rows = [
        {
            "op": e.key,
            "calls_per_update": e.count / 10,
            "self_ms_per_update": round(e.self_cpu_time_total / 10 / 1e3, 3),
            "share": round(e.self_cpu_time_total / total_self, 4),
        }
        for e in ops[:25]
    ]
    calls = sum(e.count for e in prof.key_averages()) / 10

    bench = {}
    if args.learner_bench:
        for name in args.learner_benches.split(","):
            bench[name] = learner_bench(args.learner_bench, limit_ms, update_ms, name)
            print(f"learner bench {name}: {bench[name]['criterion_ms']} ms,"
                  f" {bench[name]['ratio_to_limit']}x the limit, {bench[name]['ratio_to_eager']}x eager PyTorch")

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out = {
        "what": "issue 45 item 1: the update's floating-point work and this host's product rate (scripts/update_limit.py, an eager PyTorch replica of Learner::update)",
        "commit": commit,
        "command": " ".join([".venv/bin/python"] + sys.argv),
        "host": f"{cpu_model()}, {os.cpu_count()} cores",
        "torch": torch.__version__,
        "threads": args.threads,
        "batch": args.batch,
        "shapes": {"agents": N, "obs": OBS, "option_dims": list(DIMS), "hidden": H, "features": E, "attention": A},
        "flops": flops,
        "gflop": round(flops / 1e9, 3),
        "flops_by_op": by_op,
        "product_rate_gflops_per_s": round(rate / 1e9, 1),
        "product_2048_median_ms": round(product_ms, 3),
        "limit_ms": round(limit_ms, 2),
        "eager_update_median_ms": round(update_ms, 2),
        "eager_update_runs_ms": [round(r, 2) for r in runs],
        "eager_ratio_to_limit": round(update_ms / limit_ms, 2),
        "operator_calls_per_update": calls,
        "ops": op_rows,
    }
    if bench:
        out["learner_bench"] = bench if len(bench) > 1 else next(iter(bench.values()))
    print(
        f"{flops / 1e9:.3f} GFLOP an update at batch {args.batch}; product rate {rate / 1e9:.1f} GFLOP/s;"
        f" limit {limit_ms:.1f} ms; eager PyTorch {update_ms:.1f} ms ({update_ms / limit_ms:.2f}x the limit);"
        f" {calls:.0f} operator calls an update"
    )
    for r in op_rows[:12]:
        print(f"  {r['op']:<40} {r['calls_per_update']:>6.0f} calls {r['self_ms_per_update']:>8.2f} ms {100 * r['share']:5.1f}%")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
            fh.write("\n")


if __name__ == "__main__":
    main()
