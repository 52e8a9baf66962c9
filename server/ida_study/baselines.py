"""The paper's baselines beside IDA: an MLP copilot and the intervention-penalty agent.

**MLP copilot** (`MLPCopilot`): a deterministic network a_c = tanh(f(s̃, a_p)) on the goal-masked
state s̃ (8 values) and the pilot's action a_p, behaviour-cloned on the same kind of goal-masked
expert demonstrations as the diffusion copilot (`ida_study.train.mlp_copilot`). It plays the
diffusion copilot's role in the ``mlp_copilot`` (always executed) and ``mlp_ia`` (executed when
intervention assistance says so) control modes.

**Intervention penalty** (`PenaltyAgent`, after Tan et al. 2022, "On optimizing interventions in
shared autonomy"): an agent that sees s̃ and a_p and decides each step whether to take over, paying
a fixed penalty per takeover during training. Its two values Q(s̃, a_p, defer) and
Q(s̃, a_p, take over) are learned by double DQN with surrogate pilots
(`ida_study.train.penalty`); when it takes over it executes its action head's action. In the
shipped version the action head is the MLP copilot above, frozen (warm start), so what the agent
learns is *when* to take over; see docs/model_card.md for how that differs from Tan et al.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
MLP_COPILOT_FILE = "mlp_copilot.pt"
PENALTY_FILE = "penalty.pt"


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class MLPCopilot(nn.Module):
    """a_c = tanh(f([s̃, a_p])): goal-masked state and pilot action in, action out."""

    def __init__(self, hidden: tuple[int, ...] = (256, 256)) -> None:
        super().__init__()
        self.hidden = tuple(hidden)
        self.net = mlp([10, *hidden, 2], nn.Tanh())

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state[..., :8], action], dim=-1))

    @torch.no_grad()
    def __call__(self, state: np.ndarray, action: np.ndarray, gamma=None,  # type: ignore[override]
                 generator: torch.Generator | None = None) -> np.ndarray:
        """Copilot action(s) for (B, 8) states and (B, 2) pilot actions (γ and generator are unused:
        the same call as the diffusion copilot's, so the controller can hold either)."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float32))
        a = torch.as_tensor(np.asarray(action, dtype=np.float32))
        return self.forward(s, a).numpy()

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"hidden": list(self.hidden), "net": self.net.state_dict(), **(extra or {})}, path)


def load_mlp_copilot(path: str | Path | None = None) -> MLPCopilot:
    path = Path(path) if path is not None else WEIGHTS_DIR / MLP_COPILOT_FILE
    if not path.exists():
        raise FileNotFoundError(f"MLP copilot weights not found at {path}; train them with "
                                "`ida-study train mlp-copilot`")
    state = torch.load(path, map_location="cpu", weights_only=False)
    model = MLPCopilot(tuple(state["hidden"]))
    model.net.load_state_dict(state["net"])
    model.eval()
    return model


class PenaltyAgent(nn.Module):
    """Takeover values Q(s̃, a_p, ·) over {defer, take over} plus an action head for takeovers."""

    def __init__(self, action_head: MLPCopilot, hidden: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        self.hidden = tuple(hidden)
        self.action_head = action_head
        for p in self.action_head.parameters():
            p.requires_grad_(False)
        # input: goal-masked state, the pilot's action, the action the agent would take over with
        self.q = mlp([12, *hidden, 2])

    def values(self, state: torch.Tensor, pilot: torch.Tensor, takeover: torch.Tensor) -> torch.Tensor:
        return self.q(torch.cat([state[..., :8], pilot, takeover], dim=-1))

    @torch.no_grad()
    def decide(self, state: np.ndarray, pilot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(take over (B,) bool, the agent's action (B, 2), Q(take over) − Q(defer) (B,))."""
        s = torch.as_tensor(np.asarray(state, dtype=np.float32))[..., :8]
        p = torch.as_tensor(np.asarray(pilot, dtype=np.float32))
        a = self.action_head.forward(s, p)
        q = self.values(s, p, a)
        gap = q[:, 1] - q[:, 0]
        return (gap > 0).numpy(), a.numpy(), gap.numpy()

    def save(self, path: str | Path, extra: dict | None = None) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        torch.save({"hidden": list(self.hidden), "q": self.q.state_dict(),
                    "action_head": {"hidden": list(self.action_head.hidden),
                                    "net": self.action_head.net.state_dict()}, **(extra or {})}, path)


def load_penalty(path: str | Path | None = None) -> PenaltyAgent:
    path = Path(path) if path is not None else WEIGHTS_DIR / PENALTY_FILE
    if not path.exists():
        raise FileNotFoundError(f"penalty-agent weights not found at {path}; train them with "
                                "`ida-study train penalty`")
    state = torch.load(path, map_location="cpu", weights_only=False)
    head = MLPCopilot(tuple(state["action_head"]["hidden"]))
    head.net.load_state_dict(state["action_head"]["net"])
    agent = PenaltyAgent(head, tuple(state["hidden"]))
    agent.q.load_state_dict(state["q"])
    agent.eval()
    return agent
