"""Control modes — the one implementation used by the server, the benchmark and the bots.

``pilot``: execute the pilot's action. ``copilot``: always execute the diffusion copilot's action
(Yoneda et al.). ``ida``: execute the copilot's action only when intervention assistance says so.
`Controller.decide` handles a batch of sessions — each with its own mode, γ and goal space — with one
batched copilot pass and one batched Q evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ida_study.diffusion import COPILOT_FILE, load_copilot
from ida_study.envs import PAD_POSITIONS
from ida_study.expert import EXPERT_FILE, Expert, load_expert
from ida_study.ia import intervention

MODES = ("pilot", "copilot", "ida")

# (goal-masked states (B, 8), pilot actions (B, 2), gammas (B,), generator) -> copilot actions (B, 2)
Copilot = Callable[..., np.ndarray]


@dataclass
class Decision:
    executed: np.ndarray  # (B, 2) the action sent to the env
    copilot: np.ndarray  # (B, 2) the copilot's proposal; NaN rows in pilot mode
    intervened: np.ndarray  # (B,) bool; always False outside IDA mode
    advantage: np.ndarray  # (B,) IA advantage in [-1, 1]; NaN outside IDA mode


def torch_seed(rng: np.random.Generator) -> int:
    """The seed of one decision's torch generator, drawn from the caller's numpy generator."""
    return int(rng.integers(2**62))


class Controller:
    def __init__(self, expert: Expert, copilot: Copilot, default_goals: np.ndarray = PAD_POSITIONS) -> None:
        self.expert = expert
        self.copilot = copilot
        self.default_goals = np.asarray(default_goals, dtype=np.float32)

    def q(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.expert.q_t(obs, act)

    def decide(
        self,
        obs: np.ndarray,
        pilot_actions: np.ndarray,
        modes: Sequence[str],
        gammas: Sequence[float] | np.ndarray,
        goals: Sequence[np.ndarray] | None = None,
        rng: np.random.Generator | None = None,
        *,
        seed: int | None = None,
    ) -> Decision:
        """One batched decision. Randomness (the copilot's diffusion noise) comes from ``rng``, or
        from ``seed`` directly (the seed `torch_seed(rng)` would draw), or torch's global state."""
        obs = np.asarray(obs, dtype=np.float32)
        a_p = np.clip(np.asarray(pilot_actions, dtype=np.float32), -1.0, 1.0)
        b = obs.shape[0]
        modes_arr = np.asarray(modes)
        unknown = set(modes_arr.tolist()) - set(MODES)
        if unknown:
            raise ValueError(f"unknown control mode(s) {sorted(unknown)}; expected one of {MODES}")
        gam = np.broadcast_to(np.asarray(gammas, dtype=np.float64), (b,))
        if seed is None and rng is not None:
            seed = torch_seed(rng)
        gen = None if seed is None else torch.Generator().manual_seed(seed)

        copilot = np.full((b, 2), np.nan, dtype=np.float32)
        intervened = np.zeros(b, dtype=bool)
        advantage = np.full(b, np.nan, dtype=np.float32)
        executed = a_p.copy()

        assisted = np.flatnonzero(modes_arr != "pilot")
        if assisted.size:
            proposal = np.asarray(self.copilot(obs[assisted, :8], a_p[assisted], gam[assisted], generator=gen),
                                  dtype=np.float32)
            copilot[assisted] = proposal
            executed[assisted] = proposal
        ida = np.flatnonzero(modes_arr == "ida")
        if ida.size:
            goal_sets = self.default_goals if goals is None else [
                self.default_goals if goals[i] is None else goals[i] for i in ida]
            flags, adv = intervention(self.q, obs[ida], a_p[ida], copilot[ida], goal_sets)
            intervened[ida], advantage[ida] = flags, adv
            executed[ida] = np.where(flags[:, None], copilot[ida], a_p[ida])
        return Decision(executed=executed, copilot=copilot, intervened=intervened, advantage=advantage)


def load_controller(weights_dir: str | Path | None = None, q_reduce: str = "min") -> Controller:
    """The controller on the shipped (or given) expert and diffusion-copilot weights."""
    d = Path(weights_dir) if weights_dir is not None else None
    expert = load_expert(None if d is None else d / EXPERT_FILE, q_reduce=q_reduce)
    copilot = load_copilot(None if d is None else d / COPILOT_FILE)
    return Controller(expert, copilot)
