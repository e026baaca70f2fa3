#!/usr/bin/env python3
"""Generate ppo-reference.json: one PPO minibatch update in torch float64 with
Stable-Baselines3's PPO.train formulas, on fixed weights and a fixed batch.

The actor is ts2c's: one MLP (ReLU) whose output rows are [mean; log_std],
log_std clamped to [-20, 2]; log-probs are those of the pre-tanh sample u
(Normal(mean, std).log_prob(u).sum(-1)), the entropy is the Gaussian's.

Sections: config, actor / value (flat params, torch layout: per layer the
weight [out, in] then the bias), batch, loss (policy, value, entropy, total,
clip_fraction, approx_kl), actor_grad / value_grad (of the total loss, torch
layout), grad_norm (before clipping), actor_after_step / value_after_step
(after clip_grad_norm_ and one torch Adam step).

Regenerate (from this folder, in a venv with torch and numpy):
    python make_ppo_reference.py
Self-check: every gradient against central finite differences (aborts if any fails).
"""

import json
import os

import numpy as np
import torch
import torch.nn as nn

HERE = os.path.dirname(os.path.abspath(__file__))
torch.set_default_dtype(torch.float64)
torch.manual_seed(7)
rng = np.random.default_rng(7)

OBS, ACT, HIDDEN, N = 3, 2, [4, 4], 8
CFG = dict(clip_range=0.2, clip_range_vf=0.3, ent_coef=0.01, vf_coef=0.5,
           max_grad_norm=0.5, lr=3e-4, normalize_advantage=True,
           log_std_min=-20.0, log_std_max=2.0)


def mlp(sizes):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


actor = mlp([OBS] + HIDDEN + [2 * ACT])
value = mlp([OBS] + HIDDEN + [1])
# A log_std head large enough that a few entries hit the clamp at 2.
with torch.no_grad():
    actor[-1].bias[ACT:] += torch.tensor([0.3, 2.5])


def flat(net):
    out = []
    for m in net:
        if isinstance(m, nn.Linear):
            out += m.weight.detach().flatten().tolist() + m.bias.detach().tolist()
    return out


obs = torch.tensor(rng.normal(size=(N, OBS)))
with torch.no_grad():
    head = actor(obs)
    mean0, log_std0 = head[:, :ACT], head[:, ACT:].clamp(CFG["log_std_min"], CFG["log_std_max"])
    u = mean0 + torch.tensor(rng.normal(size=(N, ACT))) * log_std0.exp()
    lp0 = torch.distributions.Normal(mean0, log_std0.exp()).log_prob(u).sum(-1)
# Old log-probs off by up to 0.6 so that some ratios fall outside [0.8, 1.2].
old_log_prob = lp0 + torch.tensor(rng.uniform(-0.6, 0.6, size=N))
advantages = torch.tensor(rng.normal(size=N))
returns = torch.tensor(rng.normal(size=N))
with torch.no_grad():
    v0 = value(obs).flatten()
old_values = v0 + torch.tensor(rng.uniform(-0.6, 0.6, size=N))

actor_init, value_init = flat(actor), flat(value)


def loss_fn():
    head = actor(obs)
    mean = head[:, :ACT]
    log_std = head[:, ACT:].clamp(CFG["log_std_min"], CFG["log_std_max"])
    dist = torch.distributions.Normal(mean, log_std.exp())
    log_prob = dist.log_prob(u).sum(-1)
    entropy = dist.entropy().sum(-1)
    adv = advantages
    if CFG["normalize_advantage"]:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = torch.exp(log_prob - old_log_prob)
    pl1 = adv * ratio
    pl2 = adv * torch.clamp(ratio, 1 - CFG["clip_range"], 1 + CFG["clip_range"])
    policy_loss = -torch.min(pl1, pl2).mean()
    values = value(obs).flatten()
    c = CFG["clip_range_vf"]
    values_pred = old_values + torch.clamp(values - old_values, -c, c)
    value_loss = nn.functional.mse_loss(returns, values_pred)
    entropy_loss = -torch.mean(entropy)
    loss = policy_loss + CFG["ent_coef"] * entropy_loss + CFG["vf_coef"] * value_loss
    with torch.no_grad():
        log_ratio = log_prob - old_log_prob
        stats = dict(
            policy_loss=policy_loss.item(), value_loss=value_loss.item(),
            entropy_loss=entropy_loss.item(), loss=loss.item(),
            clip_fraction=torch.mean((torch.abs(ratio - 1) > CFG["clip_range"]).double()).item(),
            approx_kl=torch.mean((torch.exp(log_ratio) - 1) - log_ratio).item())
    return loss, stats


params = list(actor.parameters()) + list(value.parameters())
loss, stats = loss_fn()
assert 0 < stats["clip_fraction"] < 1, "some ratios clipped, some not"
loss.backward()


def grads(net):
    out = []
    for m in net:
        if isinstance(m, nn.Linear):
            out += m.weight.grad.flatten().tolist() + m.bias.grad.tolist()
    return out


actor_grad, value_grad = grads(actor), grads(value)

# Self-check: central finite differences of the loss on every parameter.
for p in params:
    g = p.grad.clone()
    with torch.no_grad():
        for idx in np.ndindex(*p.shape):
            old = p[idx].item()
            p[idx] = old + 1e-6
            up, _ = loss_fn()
            p[idx] = old - 1e-6
            down, _ = loss_fn()
            p[idx] = old
            fd = (up.item() - down.item()) / 2e-6
            assert abs(fd - g[idx].item()) < 1e-6, (idx, fd, g[idx].item())

grad_norm = torch.nn.utils.clip_grad_norm_(params, CFG["max_grad_norm"]).item()
opt = torch.optim.Adam(params, lr=CFG["lr"], betas=(0.9, 0.999), eps=1e-8)
opt.step()

out = dict(
    notes="SB3 PPO.train on one minibatch; see make_ppo_reference.py",
    config=dict(CFG, obs_dim=OBS, act_dim=ACT, hidden=HIDDEN),
    actor=actor_init, value=value_init,
    batch=dict(obs=obs.flatten().tolist(), pre_tanh=u.flatten().tolist(),
               old_log_prob=old_log_prob.tolist(), advantages=advantages.tolist(),
               returns=returns.tolist(), old_values=old_values.tolist()),
    loss=stats, actor_grad=actor_grad, value_grad=value_grad, grad_norm=grad_norm,
    actor_after_step=flat(actor), value_after_step=flat(value))
with open(os.path.join(HERE, "ppo-reference.json"), "w") as f:
    json.dump(out, f, indent=1)
print("wrote ppo-reference.json; loss", stats)
