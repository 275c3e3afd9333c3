"""How closely trained policies reproduce their own demonstrations: the chunk each policy gives for every
training window, against the demonstrated chunk, in normalised action units ([-1, 1] per channel).

    .venv/bin/python benchmarks/fit_error.py benchmarks/runs/cpu8/assembly__VITA__seed0 [RUN ...]

A run is a folder with ``policy/`` (what ``bridgepolicy train`` and the bench leave); its dataset is the one
named in ``policy/train_config.json`` unless ``--dataset`` names another. Prints one markdown row per run:

- ``chunk L1``: the mean |predicted - demonstrated| over every window, step and channel; ``executed L1``: the
  same over the n_action_steps actions a rollout executes (those after the last observed step);
- ``mean-action L1``: the same error for a policy that always gives the data's mean chunk (the scale);
- for VITA also ``AE L1`` (the decoder on the encoded demonstration, D(E(a))), and the flow's error on the
  latent, |z_hat - E(a)|^2 over the variance of E(a) across windows: 0 when the flow lands on the action
  latent, 1 when it does no better than the latents' mean.

Stochastic heads are sampled with a seeded generator (``--seed``), one sample per window.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from bridgepolicy.consistency_fm import sample_euler
from bridgepolicy.data.dataset import WindowDataset, load_dataset
from bridgepolicy.keys import ACTION
from bridgepolicy.policies.base import load_policy


def fit_error(run: Path, dataset: str | None, seed: int, batch: int = 256) -> dict[str, float | str]:
    policy = load_policy(run / "policy").eval()
    c = policy.config
    data = dataset or json.loads((run / "policy" / "train_config.json").read_text())["dataset"]
    windows = WindowDataset(load_dataset(data), horizon=c.horizon, n_obs_steps=c.n_obs_steps,
                            n_action_steps=c.n_action_steps, keys=policy.observation_keys)
    generator = torch.Generator().manual_seed(seed)
    pred, true, ae, z_err, z_act = [], [], [], [], []
    with torch.inference_mode():
        for start in range(0, len(windows), batch):
            b = windows.batch(np.arange(start, min(start + batch, len(windows))))
            action = policy.normalizer.normalize("action", b.pop(ACTION))
            obs = policy._prepare_obs(b, stacked=True)
            cond = policy.encode(obs)
            true.append(action)
            if policy.name != "vita":
                pred.append(policy.generate(cond, obs, generator))
                continue
            # VITA's generate, D(Euler(z_obs)), with its latent kept: the flow and the autoencoder on their own
            z_hat = sample_euler(policy.flow_net, policy.obs_to_latent(cond), c.num_inference_steps)
            za = policy.action_encoder(action)
            pred.append(policy.action_decoder(z_hat))
            ae.append(policy.action_decoder(za))
            z_err.append(z_hat - za)
            z_act.append(za)
    pred, true = torch.cat(pred), torch.cat(true)
    executed = slice(c.n_obs_steps - 1, c.n_obs_steps - 1 + c.n_action_steps)
    row: dict[str, float | str] = {
        "run": run.name, "head": policy.name, "windows": len(windows),
        "chunk L1": float((pred - true).abs().mean()),
        "executed L1": float((pred - true)[:, executed].abs().mean()),
        "mean-action L1": float((true - true.mean(0)).abs().mean()),
    }
    if ae:
        za = torch.cat(z_act)
        row["AE L1"] = float((torch.cat(ae) - true).abs().mean())
        row["flow error / latent variance"] = float(torch.cat(z_err).pow(2).mean() / za.var(0).mean())
        row["latent std"] = float(za.std(0).mean())
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders, each with policy/")
    ap.add_argument("--dataset", help="the demonstrations to compare with (default: the run's own)")
    ap.add_argument("--seed", type=int, default=0, help="the sampling generator's seed")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = [fit_error(run, args.dataset, args.seed) for run in args.runs]
    columns = list(dict.fromkeys(k for r in rows for k in r))
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for r in rows:
        print("| " + " | ".join(f"{r[k]:.3f}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in columns) + " |")


if __name__ == "__main__":
    main()
