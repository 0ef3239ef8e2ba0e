"""The reward scale c under this project's episode rule and under CORL's, on one D4RL-layout file.

    python -m geo_reproduce.reward_scale_rules [FILE] [--max-episode-steps 1000]

c = max_episode_steps / (max episode return − min episode return) (CORL's normalize_reward). The
project splits episodes at terminals or timeouts and keeps every row (`Transitions.episode_returns`).
CORL (algorithms/offline/iql.py at eeeeef2) reads d4rl.qlearning_dataset, which drops each timeout row
and the file's last row, then `return_reward_range` splits at terminals or every max_episode_steps rows
and leaves the trailing unfinished episode out. The CORL side is written here from the raw arrays,
independently of geo_data.
"""
from __future__ import annotations

import argparse

import h5py
import numpy as np

from geo_data.d4rl import load_hdf5


def corl_returns(rewards: np.ndarray, terminals: np.ndarray, timeouts: np.ndarray, max_episode_steps: int) -> np.ndarray:
    keep = ~timeouts.astype(bool)
    keep[-1] = False  # qlearning_dataset iterates to N − 1
    returns, ep_ret, ep_len = [], 0.0, 0
    for r, d in zip(rewards[keep], terminals[keep]):
        ep_ret, ep_len = ep_ret + float(r), ep_len + 1
        if d or ep_len == max_episode_steps:
            returns.append(ep_ret)
            ep_ret, ep_len = 0.0, 0
    return np.array(returns)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("file", nargs="?", default="datasets/hopper-medium-replay-gen.hdf5", help="a D4RL-layout HDF5 file")
    p.add_argument("--max-episode-steps", type=int, default=1000, help="the env's time limit (1000 for MuJoCo)")
    args = p.parse_args()
    with h5py.File(args.file, "r") as f:
        rewards, terminals = f["rewards"][:].reshape(-1), f["terminals"][:].reshape(-1)
        timeouts = f["timeouts"][:].reshape(-1) if "timeouts" in f else np.zeros_like(terminals)
    rules = {"project (terminals or timeouts, all rows)": load_hdf5(args.file).episode_returns(),
             "CORL (timeout rows dropped, split every 1000)": corl_returns(rewards, terminals, timeouts, args.max_episode_steps)}
    print(f"{args.file}: {len(rewards)} rows, {int(terminals.sum())} terminals, {int(timeouts.sum())} timeouts")
    print("| rule | episodes | min return | max return | c |\n|---|---|---|---|---|")
    scales = []
    for rule, returns in rules.items():
        scales.append(args.max_episode_steps / (returns.max() - returns.min()))
        print(f"| {rule} | {len(returns)} | {returns.min():.2f} | {returns.max():.2f} | {scales[-1]:.5f} |")
    print(f"CORL / project: {scales[1] / scales[0]:.5f}")


if __name__ == "__main__":
    main()
