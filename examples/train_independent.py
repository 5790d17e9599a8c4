"""Independent tabular Q-learners on grid B through the PettingZoo env, against random actions (plain numpy)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from plant.env import parallel_env  # noqa: E402


def run(grid: str, learn_steps: int, eval_steps: int, episode_steps: int, reward: str, seed: int,
        learn: bool = True) -> float:
    """Average cost per step of the evaluation phase; with learn=False every action is uniformly random."""
    env = parallel_env(grid, episode_steps=episode_steps, seed=seed)
    rng = np.random.default_rng(seed)
    q = {a: np.zeros((env.observation_space(a).n, env.action_space(a).n)) for a in env.possible_agents}
    gamma = 0.95
    obs, _ = env.reset(seed=seed)
    eval_cost, total = 0.0, learn_steps + eval_steps
    for t in range(total):
        # Explore fully for the first half of learning, then decay to 0.05 (like docs/model.md section 7, shorter).
        hold = learn_steps // 2
        eps = 1.0 if t < hold else 0.05 ** (min(t - hold, learn_steps - hold) / max(1, learn_steps - hold))
        if not learn:
            eps = 1.0
        alpha = 0.1 * 0.1 ** (min(t, learn_steps) / learn_steps)
        actions = {}
        for a in env.agents:
            row = q[a][obs[a]]
            if rng.random() < eps:
                actions[a] = int(rng.integers(row.size))
            else:  # break ties at random, else unvisited states would always "halve everything"
                actions[a] = int(rng.choice(np.flatnonzero(row == row.max())))
        nxt, rew, _, trunc, info = env.step(actions)
        cost = info[env.possible_agents[0]]["step_cost"]
        if t >= learn_steps:
            eval_cost += cost
        elif learn:
            for a in env.possible_agents:
                r = rew[a] if reward == "local" else -cost  # "global": every node learns the summed reward
                # A time limit is no terminal state: bootstrap from x' also at truncation.
                target = r + gamma * q[a][nxt[a]].max()
                q[a][obs[a], actions[a]] += alpha * (target - q[a][obs[a], actions[a]])
        obs = env.reset()[0] if any(trunc.values()) else nxt
    return eval_cost / max(1, eval_steps)


def main() -> None:
    """Train, evaluate, and compare with random actions."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--grid", default="B")
    ap.add_argument("--learn-steps", type=int, default=6000)
    ap.add_argument("--eval-steps", type=int, default=3000)
    ap.add_argument("--episode-steps", type=int, default=300)
    ap.add_argument("--reward", choices=("local", "global"), default="local",
                    help="local: each node learns from R_i (independent learners); global: from the summed reward")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    kw = dict(grid=args.grid, learn_steps=args.learn_steps, eval_steps=args.eval_steps,
              episode_steps=args.episode_steps, reward=args.reward, seed=args.seed)
    learned = run(**kw)
    rand = run(**kw, learn=False)
    print(f"grid {args.grid}, {args.reward} reward, {args.learn_steps} learning + {args.eval_steps} evaluation steps")
    print(f"average cost per step, Q-learners (epsilon 0.05): {learned:8.3f}")
    print(f"average cost per step, random actions:            {rand:8.3f}")


if __name__ == "__main__":
    main()
