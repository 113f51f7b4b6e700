"""Does the policy look? `python -m bench.looking CHECKPOINT [--trials 12] [--draws 4]`.

At the start of a one-bottle `bottles` trial both arms are at home and only the images tell which arm should
move. For each held-out seed: the arm the scripted expert moves first, and the arm each of `--draws` first chunks
of the policy moves (sampled from the same noise) with the seed's own three views, with another seed's top view
in place of its own, and with all three views of a seed whose bottle is on the other side. A policy that uses
its images follows the expert with its own views and changes its choice with the other seed's; one that ignores
them picks the same arms whatever it is shown (the noise decides). Printed per seed and in total.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from abc_core.eval.runner import observed_images, policy_state, to_joints
from abc_core.eval.sim import ExpertPolicy
from abc_core.models.policy import compose_prompt
from abc_core.sim import EVAL_SEED
from abc_core.sim.env import make_env
from abc_core.train.checkpoint import load_checkpoint

TASK, OPTIONS = "bottles", {"bottles": 1}


def arm(actions: np.ndarray, start: np.ndarray) -> str:
    """L or R: the arm whose joints a chunk moves more (the first 7 dimensions are the left arm's)."""
    moved = np.abs(actions - start[None]).max(0)
    return "L" if moved[:7].max() > moved[7:].max() else "R"


def expert_arm(seed: int, steps: int = 60) -> str:
    env = make_env(TASK, seed, render=False, **OPTIONS)
    observation = env.reset()
    start, expert, actions = observation["state"].copy(), ExpertPolicy(env, "careful", seed), []
    for _ in range(steps):
        actions.append(expert.act(observation))
        observation, _ = env.step(actions[-1])
    return arm(np.array(actions), start)


@torch.no_grad()
def first_chunk_arms(loaded, views: dict[str, np.ndarray], state: np.ndarray, prompt: str, draws: int) -> str:
    policy, norm = loaded.policy, loaded.norm
    images = observed_images(policy, {"images": views}).repeat(draws, 1, 1, 1, 1)
    space = policy.config.action_space
    normalized = norm.state.normalize(policy_state(space, state)).astype(np.float32)
    cond = policy.encode(images, torch.from_numpy(normalized)[None].repeat(draws, 1), [compose_prompt(prompt)] * draws)
    chunks = policy.sample(cond, generator=torch.Generator().manual_seed(0)).numpy()
    return "".join(arm(to_joints(space, norm.actions.unnormalize(c), state), state) for c in chunks)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a checkpoint folder")
    parser.add_argument("--trials", type=int, default=12, help="held-out seeds")
    parser.add_argument("--draws", type=int, default=4, help="first chunks per seed and views")
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = load_checkpoint(args.checkpoint)
    loaded.policy.eval()
    seeds = list(range(EVAL_SEED, EVAL_SEED + args.trials))
    first = {}
    for seed in seeds:
        env = make_env(TASK, seed, **OPTIONS)
        observation = env.reset()
        first[seed] = (expert_arm(seed), observation["images"], observation["state"].copy(), env.task.prompt)
    if len({side for side, *_ in first.values()}) < 2:
        raise SystemExit("every seed has its bottle on one side: take more --trials")
    table = Table(title=f"which arm the first chunk moves ({args.draws} draws of the same noise): {args.checkpoint}")
    for column in ("seed", "expert", "own views", "another seed's top view", "views of the other side"):
        table.add_column(column)
    totals = np.zeros(3, int)
    for seed, (side, views, state, prompt) in first.items():
        other = next(v for s, v in first.items() if v[0] != side)
        choices = [first_chunk_arms(loaded, v, state, prompt, args.draws) for v in (
            views, {**views, "top": other[1]["top"]}, other[1])]
        totals += [c.count(side) for c in choices]
        table.add_row(str(seed), side, *choices)
    n = args.draws * len(seeds)
    table.add_row("on the expert's arm", "", *(f"{t}/{n}" for t in totals))
    Console(width=160).print(table)


if __name__ == "__main__":
    main()
