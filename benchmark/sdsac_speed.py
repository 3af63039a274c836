"""Update-phase speed of sdsac_mabn.py on Pong with its default sizes, and the replay buffer's memory.

    python benchmark/sdsac_speed.py --threads 2

Prints (1) bytes per stored transition of the default 1e5 buffer, (2) gradient steps per second of one
full SD-SAC update (critic, actor, two Polyak updates) at batch 64 and hidden 512, on a buffer filled
with real Pong frames, and (3) environment steps per second once updates run, from an end-to-end run of
main(): its summary's update_sps (gradient steps per second after learning_starts, with the acting and
storing of the 10 environment steps around each; evaluation time excluded) times --update-frequency.
"""

import argparse
import copy
import importlib.util
import math
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("sdsac_mabn", ROOT / "sdsac_mabn.py")
sd = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sd)


def gradient_steps_per_second(args: "sd.Args", fill_steps: int, updates: int) -> float:
    device = torch.device("cpu")
    env = sd.make_env(args.env_id, args.seed, True, args.max_episode_frames)
    obs_shape, n_actions = env.observation_space.shape, int(env.action_space.n)
    rb = sd.ReplayBuffer(args.buffer_size, obs_shape[1:], args.n_step, args.gamma, device)
    obs, _ = env.reset(seed=args.seed)
    rb.start(obs[-1])
    for _ in range(fill_steps):
        action = env.action_space.sample()
        obs, reward, terminated, truncated, _ = env.step(action)
        rb.add(action, reward, terminated, terminated or truncated, math.log(n_actions), obs[-1])
        if terminated or truncated:
            obs, _ = env.reset()
            rb.start(obs[-1])
    env.close()

    encoder = sd.Encoder(obs_shape)
    actor = sd.Actor(encoder.out_dim, n_actions, args.actor_hidden, sd.norm_config(args, args.actor_norm))
    qf = sd.TwinCritic(encoder.out_dim, n_actions, args.critic_hidden, sd.norm_config(args, args.critic_norm))
    encoder_target, qf_target = copy.deepcopy(encoder), copy.deepcopy(qf)
    encoder_target.requires_grad_(False)
    qf_target.requires_grad_(False)
    optimizers = sd.Optimizers(
        actor=torch.optim.Adam(actor.parameters(), lr=args.policy_lr),
        qf=torch.optim.Adam([*encoder.parameters(), *qf.parameters()], lr=args.q_lr),
        alpha=None,
    )
    temperature = sd.Temperature(torch.tensor(math.log(args.alpha)), torch.tensor(args.alpha), 0.0)
    nets = sd.Nets(encoder, actor, qf, encoder_target, qf_target)
    update_critic, update_actor = sd.update_steps(nets, optimizers, temperature, args)

    def one_update() -> None:
        data = rb.sample(args.batch_size)
        update_critic(data)
        update_actor(data, None)
        sd.update_target(encoder, encoder_target, args.tau, args.target_norm_stats)
        sd.update_target(qf, qf_target, args.tau, args.target_norm_stats)

    for _ in range(5):  # burn-in
        one_update()
    start = time.perf_counter()
    for _ in range(updates):
        one_update()
    return updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (the machine's cores)")
    parser.add_argument("--updates", type=int, default=50, help="timed gradient steps")
    parser.add_argument("--env-steps", type=int, default=1000, help="environment steps of the end-to-end update phase")
    cli = parser.parse_args()
    torch.set_num_threads(cli.threads)
    os.environ["OMP_NUM_THREADS"] = str(cli.threads)
    args = sd.Args(env_id="ALE/Pong-v5", cuda=False, eval_episodes=1, log_freq=10**9)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs visible; defaults: batch "
        f"{args.batch_size}, hidden {args.critic_hidden}"
    )

    rb = sd.ReplayBuffer(args.buffer_size, (84, 84), args.n_step, args.gamma, torch.device("cpu"))
    naive = 2 * sd.FRAME_STACK * 84 * 84
    print(
        f"memory per stored transition: {rb.nbytes / args.buffer_size:.0f} bytes ({rb.nbytes / 2**20:.0f} MiB for "
        f"{args.buffer_size}); obs+next_obs stacks: {naive} bytes"
    )
    del rb

    rate = gradient_steps_per_second(args, fill_steps=2000, updates=cli.updates)
    print(f"gradient steps/s (one SD-SAC update, batch {args.batch_size}): {rate:.2f}")

    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            run = replace(args, learning_starts=1000, total_timesteps=1000 + cli.env_steps, eval_freq=10**9)
            summary = sd.main(run)
        finally:
            os.chdir(cwd)
    rate = summary["update_sps"]
    print(
        f"end to end: {rate:.2f} gradient steps/s = "
        f"{rate * args.update_frequency:.1f} environment steps/s in the update phase"
    )


if __name__ == "__main__":
    main()
