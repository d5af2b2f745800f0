"""PyTorch-eager reference for one gradient step of MOPO's Gaussian-ensemble training, in the style
of OfflineRL-Kit's `EnsembleDynamicsModel` / `EnsembleDynamics.learn` (the code MOPO's numbers
come from): 7 members of batched linear layers (Swish), hidden 3 x 256 (the MOBODY paper's
MOPO network), output mean and log-variance of [s' - s, r] with learnable soft bounds, the
inverse-variance-weighted MSE plus mean log-variance, per-layer weight decay (2.5e-5 .. 1e-4),
the 0.01 bound term; batch 256 per member; Adam 1e-3.

The comparator of `mobody bench dynamics --model gaussian --torch-script scripts/torch_gaussian_step.py`.
torch is not a mobody dependency: run it with an interpreter that has it (`--torch-python`).

usage: python torch_gaussian_step.py OBS_DIM ACT_DIM STEPS   -> one JSON line with steps_per_sec
"""

import json
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

S, A, steps = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
E, B, HIDDEN = 7, 256, (256, 256, 256)
DECAYS = (2.5e-5, 5e-5, 7.5e-5, 1e-4)
torch.manual_seed(0)


class EnsembleLinear(nn.Module):
    def __init__(self, i, o, decay):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(E, i, o) / (2 * i**0.5))
        self.bias = nn.Parameter(torch.zeros(E, 1, o))
        self.decay = decay

    def forward(self, x):
        return torch.baddbmm(self.bias, x, self.weight)

    def decay_loss(self):
        return self.decay * 0.5 * (self.weight**2).sum()


dims = (S + A, *HIDDEN)
layers = nn.ModuleList(EnsembleLinear(i, o, d) for i, o, d in zip(dims[:-1], dims[1:], DECAYS, strict=False))
out_dim = S + 1
head = EnsembleLinear(HIDDEN[-1], 2 * out_dim, DECAYS[-1])
max_logvar = nn.Parameter(torch.ones(out_dim) * 0.5)
min_logvar = nn.Parameter(torch.ones(out_dim) * -10.0)
params = [*layers.parameters(), *head.parameters(), max_logvar, min_logvar]
opt = torch.optim.Adam(params, 1e-3)
inputs, targets = torch.randn(200_000, S + A), torch.randn(200_000, out_dim)


def forward(x):
    for layer in layers:
        x = F.silu(layer(x))
    mean, logvar = head(x).chunk(2, dim=-1)
    logvar = max_logvar - F.softplus(max_logvar - logvar)
    logvar = min_logvar + F.softplus(logvar - min_logvar)
    return mean, logvar


def step():
    rows = torch.randint(0, len(inputs), (E, B))
    x, y = inputs[rows], targets[rows]
    mean, logvar = forward(x)
    loss = (((mean - y) ** 2) * torch.exp(-logvar)).mean(dim=(1, 2)).sum() + logvar.mean(dim=(1, 2)).sum()
    loss = loss + sum(layer.decay_loss() for layer in layers) + head.decay_loss()
    loss = loss + 0.01 * max_logvar.sum() - 0.01 * min_logvar.sum()
    opt.zero_grad()
    loss.backward()
    opt.step()


for _ in range(10):
    step()
start = time.perf_counter()
for _ in range(steps):
    step()
print(
    json.dumps(
        {
            "phase": "gaussian-dynamics",
            "impl": "torch-eager",
            "obs_dim": S,
            "act_dim": A,
            "ensemble": E,
            "batch": B,
            "steps": steps,
            "steps_per_sec": steps / (time.perf_counter() - start),
            "threads": torch.get_num_threads(),
        }
    )
)
