"""What DDPG's Critic-III sees in T mode on LQR-v0: the check behind docs/small-scale/README.md (issue 11).

    python benchmark/critic_iii_check.py results/lqr-modes                   # every LQR run below the folder
    python benchmark/critic_iii_check.py results/lqr-modes --batches 50 --json critic_iii.json

For each run it loads the last checkpoint (the networks and the replay buffer), draws --batches batches of the run's
batch size from the buffer, runs Actor-II in the run's letter and Critic-III in T and in E, moving no statistic, and
prints one row (means over the batches):
  cond(s,a), cond(s',a')   the smaller over the larger singular value of the centered batch [s, a] that Critic-II
                           normalizes, and of [s', mu'(s')] that Critic-III normalizes: 0 is a batch on a line
  target err T / E         || Q'(s', mu'(s')) - Q*(s', mu'(s')) || / || Q* ||, the target critic in T (batch
                           statistics) and in E (running statistics)
  target err T@(s,a)       the target critic in T, but with the batch statistics of Critic-II's batch (s, a)
                           (MLP.with_batch_stats): T mode without Critic-III's own batch statistics
  unit std III/II p5, median   per first-layer unit (before its norm), its std over Critic-III's batch over its
                           std over Critic-II's; T mode divides by the former. A unit nearly orthogonal to the
                           line that (s', mu'(s')) lies on has a small ratio, and T mode amplifies it by 1/ratio

Why it matters: DDPG's mu'(s') has no noise, so Critic-III's batch lies near a line while Critic-II's buffer batch
(exploration noise on a) does not; in T mode each batch is normalized by its own statistics, so Critic-III evaluates
the critic under another normalization than the one Critic-II trains it under.
"""

import argparse
import copy
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def load_ddpg():
    spec = importlib.util.spec_from_file_location("ddpg_mabn", REPO / "ddpg_mabn.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def condition(x: torch.Tensor) -> float:
    sv = torch.linalg.svdvals(x - x.mean(0))
    return float(sv[-1] / sv[0])


@torch.no_grad()
def check_batch(
    ddpg, args, actor_target, qf_target, obs: torch.Tensor, next_obs: torch.Tensor, actions: torch.Tensor
) -> dict:
    """One batch's figures: Actor-II in the run's letter, Critic-III in T and in E. A T pass moves the running
    statistics, so each pass restores them after itself."""

    def target(s: torch.Tensor, letter: str) -> tuple[torch.Tensor, torch.Tensor]:
        saved = [copy.deepcopy(net.state_dict()) for net in (actor_target, qf_target)]
        ddpg.set_mode(actor_target, args.actor_modes[1])
        a = actor_target(s)
        ddpg.set_mode(qf_target, letter)
        q = qf_target(s, a)
        for net, state in zip((actor_target, qf_target), saved, strict=True):  # undo what the T passes moved
            net.load_state_dict(state)
        return a, q

    out = {"cond(s,a)": condition(torch.cat([obs, actions], 1))}
    next_actions, q_e = target(next_obs, "E")
    out["cond(s',a')"] = condition(torch.cat([next_obs, next_actions], 1))
    q_star = torch.as_tensor(ddpg.lqr_q_star(next_obs[:, 0].numpy(), next_actions[:, 0].numpy(), args.gamma))
    for letter, q in (("T", target(next_obs, "T")[1]), ("E", q_e)):
        out[f"target err {letter}"] = float((q - q_star).norm() / q_star.norm())
    # the same target network in T, but normalizing with the statistics of Critic-II's batch (s, a)
    x2, x3 = torch.cat([obs, actions], 1), torch.cat([next_obs, next_actions], 1)
    q_ref = qf_target.net.with_batch_stats(x3, x2)[0, :, 0]
    out["target err T@(s,a)"] = float((q_ref - q_star).norm() / q_star.norm())
    # the first layer's units before the norm: their std over Critic-III's batch over that over Critic-II's
    first = qf_target.net.net[0]
    ratio = first(x3.T.unsqueeze(0)).std(-1) / first(x2.T.unsqueeze(0)).std(-1)
    out["unit std III/II p5"], out["unit std III/II median"] = (
        float(v) for v in ratio.flatten().quantile(torch.tensor([0.05, 0.5]))
    )
    return out


def check_run(ddpg, checkpoint: Path, batches: int, seed: int = 0) -> dict:
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    args = ddpg.Args(**state["config"])
    env = ddpg.make_env(args.env_id, args.seed)
    actor_target = ddpg.Actor(env, args.actor_hidden, ddpg.norm_config(args, args.actor_norm))
    qf_target = ddpg.Critic(env, args.critic_hidden, ddpg.norm_config(args, args.critic_norm))
    actor_target.load_state_dict(state["objects"]["actor_target"])
    qf_target.load_state_dict(state["objects"]["qf_target"])
    buffer = state["objects"]["buffer"]
    n = len(buffer["obs"])
    g = torch.Generator().manual_seed(seed)
    rows = []
    with torch.no_grad():
        for _ in range(batches):
            idx = torch.randint(n, (args.batch_size,), generator=g)
            obs, next_obs, actions = (torch.as_tensor(buffer[k][idx]).float() for k in ("obs", "next_obs", "actions"))
            rows.append(check_batch(ddpg, args, actor_target, qf_target, obs, next_obs, actions))
    return {"critic_modes": args.critic_modes, "steps": state["step"]} | {
        k: float(np.mean([r[k] for r in rows])) for k in rows[0]
    }


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="a run folder or a folder of them (searched for checkpoints/step_*.pt)")
    parser.add_argument("--batches", type=int, default=20, help="batches per run (the run's batch size each)")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    args = parser.parse_args(argv)
    ddpg = load_ddpg()
    runs = sorted({p.parent.parent for p in args.root.rglob("checkpoints/step_*.pt")})
    if not runs:
        parser.error(f"no checkpoint (checkpoints/step_*.pt) under {args.root}")
    rows = []
    for run_dir in runs:
        last = max(run_dir.glob("checkpoints/step_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
        if json.loads((run_dir / "config.json").read_text())["args"]["env_id"] != "LQR-v0":
            continue
        rows.append({"run": run_dir.parent.parent.name} | check_run(ddpg, last, args.batches))
    if not rows:
        parser.error(f"no LQR-v0 run under {args.root}")
    columns = list(rows[0])
    print("| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|")
    for row in rows:
        print("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in row.values()) + " |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    sys.exit(main() and 0)
