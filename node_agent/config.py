"""Learning config of a distributor: discount and the alpha / epsilon schedules (SPEC section 6)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LearningConfig:
    """Learning-rule constants; schedules are stated over the learning phase, so they scale with it."""

    gamma: float = 0.95  # discount per tick [paper]
    alpha0: float = 0.1  # learning rate at tick 0 [paper]
    alpha_decay: float = 0.1  # alpha falls by this factor over the learning phase [choice]
    eps_hold_frac: float = 0.5  # fraction of learning with epsilon = 1 [paper: 30000 of 60000]
    eps_final: float = 0.05  # epsilon at the end of learning [choice]
    eval_epsilon: float = 0.05  # exploration during evaluation [paper]

    def alpha(self, t: int, learn_steps: int) -> float:
        """Learning rate for the transition of tick t: alpha0 * alpha_decay ** (t / learn_steps)."""
        return self.alpha0 * self.alpha_decay ** (t / learn_steps)

    def epsilon(self, t: int, learn_steps: int) -> float:
        """Exploration rate when acting at tick t (1, then geometric decay, then eval_epsilon)."""
        if t >= learn_steps:
            return self.eval_epsilon
        hold = int(round(self.eps_hold_frac * learn_steps))
        if t < hold:
            return 1.0
        return self.eps_final ** ((t - hold) / max(1, learn_steps - hold))
