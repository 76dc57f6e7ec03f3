#!/usr/bin/env python3
"""PyTorch twin of the PreCo-shared actor-critic and its PPO update (benchmark only).

Trains on one synthetic random batch (fixed seed) and times only the update:
per iteration, `epochs` passes over the batch in `minibatches` minibatches, a
fresh permutation each epoch, Adam (lr 2.5e-4, eps 1e-5), global grad-norm
clip 0.5. Prints one JSON object (see README.md).
"""
import argparse
import json
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

N_MATERIALS = 5
ACTION_STD = 0.2
CLIP, VALUE_CLIP, VALUE_COEF, ENTROPY_COEF = 0.1, 0.1, 0.5, 0.01
LR, ADAM_EPS, MAX_GRAD_NORM = 2.5e-4, 1e-5, 0.5


class Layer(nn.Module):
    """Pre-LayerNorm residual block: x + MHA(LN1 x), then x + W2 relu(W1 LN2 x)."""

    def __init__(self, d, ff, heads):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, dropout=0.0, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Linear(ff, d))

    def forward(self, x, pad):
        h = self.ln1(x)
        x = x + self.attn(h, h, h, key_padding_mask=pad, need_weights=False)[0]
        return x + self.ff(self.ln2(x))


class Encoder(nn.Module):
    """E = Linear(X) * sqrt(d) + P, then L pre-LN layers; no final LayerNorm."""

    def __init__(self, n, f, d, ff, heads, layers):
        super().__init__()
        self.embed = nn.Linear(f, d)
        self.pos = nn.Parameter(torch.randn(n, d) * 0.02)
        self.scale = math.sqrt(d)
        self.layers = nn.ModuleList(Layer(d, ff, heads) for _ in range(layers))

    def forward(self, x, pad):
        h = self.embed(x) * self.scale + self.pos
        for layer in self.layers:
            h = layer(h, pad)
        return h


def head(inp, out, act):
    return nn.Sequential(nn.Linear(inp, 64), act(), nn.Linear(64, out))


class ActorCritic(nn.Module):
    def __init__(self, a):
        super().__init__()
        enc = lambda: Encoder(a.cells, a.token_dim, a.d_model, a.d_ff, a.heads, a.layers)
        dec_in = a.d_model + a.other_dim + a.token_dim
        self.actor_enc, self.critic_enc = enc(), enc()
        self.design_head = head(dec_in, N_MATERIALS, nn.Tanh)
        self.control_head = head(dec_in, 1, nn.Tanh)  # followed by tanh -> mean
        self.critic_head = head(dec_in, 1, nn.ReLU)

    @staticmethod
    def decoder_input(enc, g, x):
        return torch.cat([enc, g.unsqueeze(1).expand(-1, x.shape[1], -1), x], dim=-1)

    def forward(self, x, g, pad):
        """Returns design logits [B,N,5], control mean [B,N], value [B]."""
        za = self.decoder_input(self.actor_enc(x, pad), g, x)
        logits = self.design_head(za)
        mu = torch.tanh(self.control_head(za)).squeeze(-1)
        zc = self.decoder_input(self.critic_enc(x, pad), g, x)
        v_tok = self.critic_head(zc).squeeze(-1)
        live = (~pad).float()
        value = (v_tok * live).sum(1) / live.sum(1)
        return logits, mu, value


def logp_entropy(logits, mu, b):
    """Per-row log-probability and entropy; design or control chosen by is_design."""
    logsm = F.log_softmax(logits, dim=-1)
    d_logp = (logsm * b["design_onehot"]).sum((1, 2))
    d_ent = -(logsm.exp() * logsm).sum((1, 2))
    actuator = 1.0 - b["act_mask"]
    # Normal(mu, sigma): log_prob and (constant) entropy, summed over actuator cells.
    log_norm = math.log(ACTION_STD) + 0.5 * math.log(2 * math.pi)
    c_logp = ((-0.5 * ((b["action"] - mu) / ACTION_STD) ** 2 - log_norm) * actuator).sum(1)
    c_ent = (0.5 + log_norm) * actuator.sum(1)
    d = b["is_design"]
    return torch.where(d, d_logp, c_logp), torch.where(d, d_ent, c_ent)


def ppo_loss(model, b):
    logits, mu, value = model(b["x"], b["g"], b["pad"])
    logp, entropy = logp_entropy(logits, mu, b)
    adv = b["adv"]
    ratio = torch.exp(logp - b["old_logp"])
    l_pi = -torch.min(ratio * adv, ratio.clamp(1 - CLIP, 1 + CLIP) * adv).mean()
    v_clip = b["old_v"] + (value - b["old_v"]).clamp(-VALUE_CLIP, VALUE_CLIP)
    l_v = 0.5 * torch.max((value - b["ret"]) ** 2, (v_clip - b["ret"]) ** 2).mean()
    return VALUE_COEF * l_v + l_pi - ENTROPY_COEF * entropy.mean()


def synthetic_batch(a, gen):
    B, N = a.batch, a.cells
    n_design = round(B * a.design_fraction)
    is_design = torch.zeros(B, dtype=torch.bool)
    is_design[torch.randperm(B, generator=gen)[:n_design]] = True
    pad = torch.rand(B, N, generator=gen) < 0.3
    pad[torch.arange(B), torch.randint(0, N, (B,), generator=gen)] = False  # never all padded
    pad[is_design] = False
    act_mask = ((torch.rand(B, N, generator=gen) >= 0.4) | pad).float()  # 1 = not an actuator
    materials = torch.randint(0, N_MATERIALS, (B, N), generator=gen)
    return {
        "x": torch.randn(B, N, a.token_dim, generator=gen),
        "g": torch.randn(B, a.other_dim, generator=gen),
        "pad": pad,
        "act_mask": act_mask,
        "is_design": is_design,
        "design_onehot": F.one_hot(materials, N_MATERIALS).float(),
        "action": torch.randn(B, N, generator=gen).clamp(-1, 1),
        "old_logp": torch.randn(B, generator=gen) - 5.0,
        "old_v": torch.randn(B, generator=gen),
        "ret": torch.randn(B, generator=gen),
        "adv": torch.randn(B, generator=gen),
    }


def update(model, opt, params, batch, a, gen):
    """One PPO update: epochs x minibatches over the batch."""
    mb = a.batch // a.minibatches
    for _ in range(a.epochs):
        perm = torch.randperm(a.batch, generator=gen)
        for i in range(a.minibatches):
            idx = perm[i * mb:(i + 1) * mb]
            loss = ppo_loss(model, {k: v[idx] for k, v in batch.items()})
            opt.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, MAX_GRAD_NORM)
            opt.step()
    return loss.item()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layers", type=int, default=3)
    p.add_argument("--d-model", type=int, default=128)
    p.add_argument("--d-ff", type=int, default=256)
    p.add_argument("--heads", type=int, default=1)
    p.add_argument("--token-dim", type=int, default=54)
    p.add_argument("--other-dim", type=int, default=14)
    p.add_argument("--cells", type=int, default=25)
    p.add_argument("--batch", type=int, default=5120, help="samples per iteration")
    p.add_argument("--epochs", type=int, default=8)
    p.add_argument("--minibatches", type=int, default=8)
    p.add_argument("--iterations", type=int, default=3, help="timed, after 1 warm-up")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--design-fraction", type=float, default=0.002)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print only the JSON object")
    a = p.parse_args()
    if a.batch % a.minibatches:
        p.error("--batch must be divisible by --minibatches")

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)
    model = ActorCritic(a)
    params = list(model.parameters())
    opt = torch.optim.Adam(params, lr=LR, eps=ADAM_EPS)
    batch = synthetic_batch(a, gen)

    update(model, opt, params, batch, a, gen)  # warm-up, untimed
    times, cpu_times, loss = [], [], float("nan")
    for _ in range(a.iterations):
        t0, c0 = time.perf_counter(), time.process_time()
        loss = update(model, opt, params, batch, a, gen)
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    seconds = sum(times)

    config = {k: v for k, v in vars(a).items() if k != "json"}
    result = {
        "config": config,
        "samples_epochs_per_sec": a.batch * a.epochs * a.iterations / seconds,
        "seconds_per_iteration": seconds / a.iterations,
        "iteration_seconds": times,
        "median_seconds_per_iteration": statistics.median(times),
        "min_seconds_per_iteration": min(times),
        "iteration_cpu_seconds": cpu_times,  # process CPU time; ~= wall at 1 thread when idle
        "n_params": sum(t.numel() for t in params),
        "n_design_rows": int(batch["is_design"].sum()),
        "final_loss": loss,
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
    }
    if not a.json:
        print(f"# torch {torch.__version__}, {result['threads']} thread(s), "
              f"{result['n_params']} params, {result['seconds_per_iteration']:.3f} s/iteration")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
