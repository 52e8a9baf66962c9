"""Train the intervention-penalty agent (after Tan et al. 2022) with surrogate pilots.

Each step the agent sees the goal-masked state s̃, the pilot's action a_p and the action a_c its
action head would take over with, and chooses u ∈ {defer, take over}; the env executes a_c if it
takes over and a_p otherwise, and the agent's reward is the env's reward minus ``penalty`` per
takeover. Q(s̃, a_p, a_c, u) is learned by double DQN (Huber loss, Polyak-averaged target, ε-greedy
exploration decaying linearly) on ``n_envs`` envs stepped together, each flown by one of the
training pilots (``pilots``, assigned round robin; the human-like pilot is never used in training,
so it stays a held-out test pilot). The action head is the behaviour-cloned MLP copilot, frozen.

Checkpoints (networks, optimiser, replay buffer, counters, random states) every
``checkpoint_every`` transitions into ``run_dir`` and resumes from there.
"""

from __future__ import annotations

import time
from collections import Counter, deque
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F
from tqdm import tqdm

from ida_study.baselines import MLPCopilot, PenaltyAgent
from ida_study.envs import GoalLunarLander
from ida_study.expert import Expert
from ida_study.pilots import make_pilot


@dataclass
class PenaltyConfig:
    transitions: int = 300_000
    penalty: float = 1.0  # reward cost of one takeover step (tuned: docs/model_card.md)
    pilots: tuple[str, ...] = ("noisy", "laggy", "expert")
    n_envs: int = 30
    gamma: float = 0.99
    lr: float = 3e-4
    batch_size: int = 256
    buffer_size: int = 300_000
    learning_starts: int = 10_000
    grad_every: int = 1  # gradient steps per tick of n_envs transitions
    tau: float = 0.005
    eps_start: float = 1.0
    eps_end: float = 0.05
    eps_fraction: float = 0.3  # of all transitions, to decay ε over
    hidden: tuple[int, ...] = (128, 128)
    seed: int = 0
    checkpoint_every: int = 50_000
    log_every: int = 20_000

    @classmethod
    def quick(cls) -> PenaltyConfig:
        return cls(transitions=1_500, n_envs=6, learning_starts=300, batch_size=32, buffer_size=5_000,
                   hidden=(16, 16), checkpoint_every=900, log_every=600)


class _Replay:
    def __init__(self, size: int) -> None:
        self.x = np.zeros((size, 12), dtype=np.float32)
        self.u = np.zeros(size, dtype=np.int64)
        self.r = np.zeros(size, dtype=np.float32)
        self.x2 = np.zeros((size, 12), dtype=np.float32)
        self.done = np.zeros(size, dtype=np.float32)
        self.size, self.n, self.pos = size, 0, 0

    def add(self, x, u, r, x2, done) -> None:
        i = self.pos
        self.x[i], self.u[i], self.r[i], self.x2[i], self.done[i] = x, u, r, x2, done
        self.pos = (i + 1) % self.size
        self.n = min(self.n + 1, self.size)

    def state(self) -> dict:
        k = self.n
        return {"x": self.x[:k], "u": self.u[:k], "r": self.r[:k], "x2": self.x2[:k], "done": self.done[:k],
                "pos": self.pos}

    def load(self, st: dict) -> None:
        k = len(st["u"])
        self.x[:k], self.u[:k], self.r[:k], self.x2[:k], self.done[:k] = st["x"], st["u"], st["r"], st["x2"], st["done"]
        self.n, self.pos = k, int(st["pos"])


def train_penalty(expert: Expert, head: MLPCopilot, cfg: PenaltyConfig, run_dir: Path, out: Path) -> dict:
    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    agent = PenaltyAgent(head, cfg.hidden)
    target = PenaltyAgent(head, cfg.hidden)
    target.q.load_state_dict(agent.q.state_dict())
    opt = torch.optim.Adam(agent.q.parameters(), lr=cfg.lr)
    replay = _Replay(cfg.buffer_size)
    done_n, episodes, grad_steps = 0, 0, 0
    rng = np.random.default_rng(cfg.seed)
    ckpt = run_dir / "penalty_ckpt.pt"
    if ckpt.exists():
        st = torch.load(ckpt, weights_only=False)
        agent.q.load_state_dict(st["q"])
        target.q.load_state_dict(st["target"])
        opt.load_state_dict(st["opt"])
        replay.load(st["replay"])
        done_n, episodes, grad_steps = st["transitions"], st["episodes"], st["grad_steps"]
        rng.bit_generator.state = st["rng"]
        torch.set_rng_state(st["torch_rng"])
        print(f"[penalty] resumed from {ckpt} at {done_n} transitions", flush=True)

    n = cfg.n_envs
    kinds = [cfg.pilots[i % len(cfg.pilots)] for i in range(n)]
    pilots = {k: make_pilot(k, expert, seed=cfg.seed * 1000 + episodes + j, n=n)
              for j, k in enumerate(dict.fromkeys(kinds))}
    envs = [GoalLunarLander() for _ in range(n)]
    obs = np.zeros((n, 9), dtype=np.float32)
    recent: deque[str] = deque(maxlen=300)
    takeovers: deque[float] = deque(maxlen=20_000)

    def reset(i: int) -> None:
        nonlocal episodes
        o, _ = envs[i].reset(seed=cfg.seed * 10_000_000 + episodes)
        episodes += 1
        obs[i] = o
        pilots[kinds[i]].reset(np.array([i]))

    def features(o: np.ndarray, rows: np.ndarray) -> np.ndarray:
        a_p = np.zeros((len(rows), 2), dtype=np.float32)
        for k, pilot in pilots.items():
            sel = np.array([kinds[r] == k for r in rows], dtype=bool)
            if sel.any():
                a_p[sel] = np.clip(pilot.act(o[sel], rows=rows[sel]), -1.0, 1.0)
        with torch.no_grad():
            a_c = head.forward(torch.from_numpy(o[:, :8]), torch.from_numpy(a_p)).numpy()
        return np.concatenate([o[:, :8], a_p, a_c], axis=1).astype(np.float32)

    for i in range(n):
        reset(i)
    rows = np.arange(n)
    x = features(obs, rows)
    t0, n0 = time.time(), done_n
    bar = tqdm(total=cfg.transitions, initial=done_n, desc="[penalty] transitions", unit="tr", mininterval=10)
    while done_n < cfg.transitions:
        eps = max(cfg.eps_end, cfg.eps_start - (cfg.eps_start - cfg.eps_end) * done_n
                  / max(1.0, cfg.eps_fraction * cfg.transitions))
        with torch.no_grad():
            q = agent.q(torch.from_numpy(x)).numpy()
        u = np.where(rng.random(n) < eps, rng.integers(0, 2, n), q.argmax(axis=1))
        takeovers.extend(u.tolist())
        act = np.where(u[:, None] == 1, x[:, 10:12], x[:, 8:10])
        next_obs = np.zeros_like(obs)
        rewards, term, trunc = np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool)
        for i in range(n):
            o, r, te, tr, info = envs[i].step(act[i])
            next_obs[i], rewards[i], term[i], trunc[i] = o, r - cfg.penalty * u[i], te, tr
            if te or tr:
                recent.append(info["outcome"])
        x2 = features(next_obs, rows)  # the next decision's input (bootstraps truncated episodes too)
        for i in range(n):
            replay.add(x[i], u[i], rewards[i], x2[i], float(term[i]))
        obs[:] = next_obs
        ended = np.flatnonzero(term | trunc)
        for i in ended:
            reset(int(i))
        if ended.size:
            x2[ended] = features(obs[ended], ended)
        x = x2
        done_n += n
        bar.update(n)

        if replay.n >= cfg.learning_starts:
            for _ in range(cfg.grad_every):
                idx = rng.integers(0, replay.n, cfg.batch_size)
                bx, bu = torch.from_numpy(replay.x[idx]), torch.from_numpy(replay.u[idx])
                br, bx2 = torch.from_numpy(replay.r[idx]), torch.from_numpy(replay.x2[idx])
                bd = torch.from_numpy(replay.done[idx])
                with torch.no_grad():
                    best = agent.q(bx2).argmax(dim=1, keepdim=True)  # double DQN: online picks,
                    q2 = target.q(bx2).gather(1, best).squeeze(1)  # target evaluates
                    y = br + cfg.gamma * (1.0 - bd) * q2
                qa = agent.q(bx).gather(1, bu[:, None]).squeeze(1)
                loss = F.smooth_l1_loss(qa, y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agent.q.parameters(), 10.0)
                opt.step()
                grad_steps += 1
                with torch.no_grad():
                    for p, tp in zip(agent.q.parameters(), target.q.parameters(), strict=True):
                        tp.mul_(1 - cfg.tau).add_(cfg.tau * p)

        if done_n // cfg.log_every != (done_n - n) // cfg.log_every:
            c = Counter(recent)
            tot = max(len(recent), 1)
            tqdm.write(f"[penalty] {done_n:>8d}/{cfg.transitions}  {(done_n - n0) / (time.time() - t0):6.0f} tr/s  "
                       f"eps {eps:.2f}  takeover {np.mean(takeovers):.2f}  last {tot} eps: "
                       + "  ".join(f"{k} {c[k] / tot:.2f}" for k in sorted(c)))
        if done_n // cfg.checkpoint_every != (done_n - n) // cfg.checkpoint_every:
            run_dir.mkdir(parents=True, exist_ok=True)
            torch.save({"q": agent.q.state_dict(), "target": target.q.state_dict(), "opt": opt.state_dict(),
                        "replay": replay.state(), "transitions": done_n, "episodes": episodes,
                        "grad_steps": grad_steps, "rng": rng.bit_generator.state,
                        "torch_rng": torch.get_rng_state()}, run_dir / "tmp.pt")
            (run_dir / "tmp.pt").replace(ckpt)
    bar.close()
    for env in envs:
        env.close()
    agent.eval()
    summary = {"transitions": done_n, "episodes": episodes, "grad_steps": grad_steps,
               "config": asdict(cfg)}
    agent.save(out, extra={"training": summary})
    print(f"[penalty] wrote {out}: {done_n} transitions, {episodes} episodes", flush=True)
    return summary
