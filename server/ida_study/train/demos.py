"""Collect expert demonstrations for the copilot: (goal-masked state, expert action) pairs.

The expert flies with the goal visible (deterministic actor); only episodes that land on the pad
are kept. Half the episodes start from an exploring start so the copilot sees states a struggling
pilot reaches, not only the expert's own narrow funnel.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ida_study.envs import LANDED
from ida_study.expert import Expert
from ida_study.rollout import run_vectorized


class _EpisodeBuffers:
    """Per-slot (state, action) lists; a finished episode's list moves onto its record."""

    def __init__(self) -> None:
        self.buf: dict[int, list] = {}

    def on_reset(self, slot: int, rec) -> None:
        self.buf[slot] = []

    def on_step(self, slots, obs, acts, rewards) -> None:
        for k, slot in enumerate(slots):
            self.buf[int(slot)].append((obs[k, :8].copy(), acts[k].copy()))

    def on_end(self, slot: int, rec) -> None:
        rec.extra["slot_pairs"] = self.buf.pop(slot)


@dataclass
class DemoConfig:
    pairs: int = 1_000_000
    seed: int = 10_000  # disjoint from evaluation seeds (which start at 0)
    exploring_start: float = 0.5
    n_envs: int = 256
    chunk_episodes: int = 1024
    max_episodes: int = 50_000  # give up (with an error) if the expert lands this rarely

    @classmethod
    def quick(cls) -> DemoConfig:
        return cls(pairs=300, n_envs=8, chunk_episodes=8, max_episodes=64)


def collect_demos(expert: Expert, cfg: DemoConfig, out: Path) -> dict:
    torch.set_num_threads(1)
    states: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    total, kept_eps, seen_eps, offset = 0, 0, 0, 0
    t0 = time.time()
    while total < cfg.pairs:
        if seen_eps >= cfg.max_episodes:
            raise RuntimeError(f"only {total} pairs from {kept_eps} landed episodes out of {seen_eps}: "
                               "the expert lands too rarely to collect demonstrations")
        buf = _EpisodeBuffers()
        records = run_vectorized(lambda obs, slots: expert.act(obs), cfg.chunk_episodes,
                                 seed=cfg.seed + offset, n_envs=cfg.n_envs,
                                 exploring_start=cfg.exploring_start, balanced_pads=False,
                                 on_reset=buf.on_reset, on_step=buf.on_step, on_end=buf.on_end)
        seen_eps += len(records)
        offset += cfg.chunk_episodes
        for rec in records:
            pairs = rec.extra["slot_pairs"]
            if rec.outcome == LANDED and pairs:
                kept_eps += 1
                states.append(np.stack([p[0] for p in pairs]))
                actions.append(np.stack([p[1] for p in pairs]))
                total += len(pairs)
        print(f"[demos] {total:>9d}/{cfg.pairs} pairs from {kept_eps}/{seen_eps} landed episodes "
              f"({time.time() - t0:.0f} s)", flush=True)
    s = np.concatenate(states)[: cfg.pairs].astype(np.float32)
    a = np.concatenate(actions)[: cfg.pairs].astype(np.float32)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, states=s, actions=a)
    summary = {"pairs": int(len(s)), "episodes_kept": kept_eps, "episodes_run": seen_eps,
               "seed": cfg.seed, "exploring_start": cfg.exploring_start}
    print(f"[demos] wrote {out}: {summary}", flush=True)
    return summary


def load_split(demos: Path, seed: int, holdout: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The demonstrations file's (states, actions) as tensors, and a seeded split of their indices
    into (train, held out): the same pairs are held out by every copilot trained with ``seed``."""
    data = np.load(demos)
    states = torch.from_numpy(data["states"])
    actions = torch.from_numpy(data["actions"])
    n = len(states)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    n_hold = max(1, int(holdout * n))
    return states, actions, perm[n_hold:], perm[:n_hold]
