"""OTDF's 1M-row scoring on synthetic data of hopper's dims (obs 11, act 3): 1,000,000 source rows
against 5,000 target rows, chunks of 10,000 (the reference's sizes), float32."""

import json
import time

import numpy as np

from mobody.data.dataset import Dataset
from mobody.optimal_transport import OTConfig, ot_scores


def synthetic(n, seed, shift):
    rng = np.random.default_rng(seed)
    obs = (rng.normal(size=(n, 11)) + shift).astype(np.float32)
    return Dataset(
        observations=obs,
        actions=rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=(obs + 0.1 * rng.normal(size=(n, 11))).astype(np.float32),
        terminals=np.zeros(n, bool),
        timeouts=(np.arange(n) % 1000) == 999,
    )


source, target = synthetic(1_000_000, 0, 0.3), synthetic(5_000, 1, 0.5)
start = time.perf_counter()
lines = []


def progress(info):
    lines.append(info)
    if info["epoch"] % 10 == 0:
        print(f"{time.perf_counter() - start:8.1f} s  {info['summary']}", flush=True)


scores = ot_scores(OTConfig(), source, target, progress)
total = time.perf_counter() - start
print(
    json.dumps(
        {
            "rows": len(scores),
            "seconds": round(total, 1),
            "chunks": len(lines),
            "finite": bool(np.isfinite(scores).all()),
            "min": float(scores.min()),
            "max": float(scores.max()),
        }
    )
)
