"""The learned state-only baseline: a small MLP from the ego-state history to the 12 actions, no images.

It sees what the planner's state token sees (the normalized (history, 8) raw states, `geometry.normalize_state`)
and predicts the normalized actions (12, 3) (`geometry.normalize_actions`), trained by mean squared error on the
expert's episodes of the train split (`data.split_seeds("train")`, the world only: no rendering, seconds to
train). Deterministic: seeded init and minibatches, Adam, one thread. Its plans are poses (12, 3) in the current
rear-axle frame, as the planner's; a table with it shows what the cameras add over the state alone.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from planner_service.demo.data import HORIZON, ego_state, split_seeds, targets
from planner_service.demo.world import expert_episode
from planner_service.geometry import denormalize_actions, integrate_se2, normalize_actions, normalize_state


def state_samples(cfg, seeds: list[int], ticks_per_episode: int = 24) -> tuple[torch.Tensor, torch.Tensor]:
    """(normalized states (N, history * 8), normalized actions (N, 12 * 3)) of the expert at consecutive ticks."""
    n = cfg.history
    states, actions = [], []
    for seed in seeds:
        ep = expert_episode(seed, n - 1 + ticks_per_episode + HORIZON)
        for k in range(n - 1, n - 1 + ticks_per_episode):
            states.append(np.stack([ego_state(f) for f in ep.frames[k - n + 1:k + 1]]))
            actions.append(targets(ep, k)[1])
    s = normalize_state(torch.as_tensor(np.stack(states)), cfg).flatten(1)
    a = normalize_actions(torch.as_tensor(np.stack(actions)), cfg).flatten(1)
    return s.float(), a.float()


class StateOnlyPlanner:
    """`plan(ego_states (B, history, 8) raw) -> poses (B, 12, 3)` of an MLP trained on the train split's states."""

    def __init__(self, cfg, episodes: int = 300, steps: int = 3000, hidden: int = 128, batch: int = 512,
                 seed: int = 0):
        self.cfg = cfg
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the same weights on any machine's thread count
        try:
            x, y = state_samples(cfg, split_seeds("train", episodes))
            gen = torch.Generator().manual_seed(seed)
            self.net = nn.Sequential(nn.Linear(x.shape[1], hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                                     nn.Linear(hidden, y.shape[1]))
            with torch.no_grad():
                for p in self.net.parameters():
                    p.copy_(torch.randn(p.shape, generator=gen) * (0.02 if p.ndim == 1 else p.shape[-1] ** -0.5))
            opt = torch.optim.Adam(self.net.parameters(), lr=2e-3)
            sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
            for _ in range(steps):
                idx = torch.randint(0, len(x), (batch,), generator=gen)
                loss = nn.functional.mse_loss(self.net(x[idx]), y[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
            with torch.no_grad():
                self.train_loss, self.samples = float(nn.functional.mse_loss(self.net(x), y)), len(x)
        finally:
            torch.set_num_threads(threads)
        self.net.eval()

    @torch.inference_mode()
    def plan(self, ego_states: np.ndarray) -> np.ndarray:
        s = normalize_state(torch.as_tensor(np.asarray(ego_states, np.float32)), self.cfg).flatten(1)
        a = self.net(s.float()).view(-1, HORIZON, 3)
        return integrate_se2(denormalize_actions(a, self.cfg)).numpy()
