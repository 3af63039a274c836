"""Update-phase speed of drqv2_mabn.py, where its time goes, and the replay buffer's bytes per transition.

    python benchmark/drqv2_speed.py                      # hopper_hop, DrQ-v2's sizes (batch 256, hidden 1024)
    python benchmark/drqv2_speed.py --threads 1 --updates 10

It runs the training loop's pieces from drqv2_mabn.py itself: seed steps of uniform random actions
fill the buffer (timing env physics and rendering apart), then the update phase (acting with the
networks, an update every --update-every-steps agent steps) with a timer around each part. Frames/s
counts frames as DrQ-v2 does (--action-repeat per agent step) over the whole update phase.
"""

import importlib.util
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

SCRIPT = Path(__file__).resolve().parents[1] / "drqv2_mabn.py"


@dataclass
class Options:
    env_id: str = "hopper_hop"
    """the DMC task"""
    seed_steps: int = 600
    """agent steps of random actions that fill the buffer first (more than one 500-step episode)"""
    updates: int = 4
    """updates to time in the update phase (one every --update-every-steps agent steps)"""
    batch_size: int = 256
    """update batch size (DrQ-v2: 256)"""
    hidden: int = 1024
    """hidden width of actor and critic heads (DrQ-v2: 1024)"""
    threads: int = 0
    """torch intra-op threads; 0 keeps torch's default"""
    cuda: bool = True
    """use CUDA when it is available"""


def load_script():
    spec = importlib.util.spec_from_file_location("drqv2_mabn", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(opt: Options) -> None:
    drq = load_script()
    if opt.threads:
        torch.set_num_threads(opt.threads)
    device = torch.device("cuda" if torch.cuda.is_available() and opt.cuda else "cpu")
    args = drq.Args(
        env_id=opt.env_id, batch_size=opt.batch_size, actor_hidden=(opt.hidden,) * 2, critic_hidden=(opt.hidden,) * 2
    )
    drq.check_args(args)
    env = drq.PixelEnv(args.env_id, args.seed, args.frame_stack, args.action_repeat)
    nets = drq.make_nets(env.obs_shape, env.act_dim, args, device)
    optimizers = drq.Optimizers(
        encoder=drq.make_optimizer(nets.encoder.parameters(), args, args.q_lr),
        actor=drq.make_optimizer(nets.actor.parameters(), args, args.policy_lr),
        critic=drq.make_optimizer(nets.critic.parameters(), args, args.q_lr),
    )
    update_critic, update_actor = drq.update_steps(nets, optimizers, args)
    steps = opt.seed_steps + opt.updates * args.update_every_steps
    rb = drq.FrameReplayBuffer(
        steps + steps // 100 + 4, (3, 84, 84), env.act_dim, args.frame_stack, args.n_step, args.gamma, args.seed
    )

    # rendering is timed by wrapping the env's frame grab; physics is the rest of env.step
    timers = dict.fromkeys(
        [
            "render",
            "physics",
            "act",
            "replay sample",
            "update: critic step (+ encoder)",
            "update: actor step + target",
        ],
        0.0,
    )
    frame_grab = env._frame

    def timed_frame(time_step):
        t = time.perf_counter()
        out = frame_grab(time_step)
        timers["render"] += time.perf_counter() - t
        return out

    env._frame = timed_frame

    def env_step(action):
        render_before, t = timers["render"], time.perf_counter()
        result = env.step(action)
        timers["physics"] += time.perf_counter() - t - (timers["render"] - render_before)
        return result

    obs = env.reset()
    rb.add_first(env.frame)
    t_seed = time.perf_counter()
    for _ in range(opt.seed_steps):
        obs, reward, discount, last = env_step(np.random.uniform(-1, 1, env.act_dim).astype(np.float32))
        rb.add(env.frame, np.zeros(env.act_dim, np.float32), reward, discount, last)
        if last:
            obs = env.reset()
            rb.add_first(env.frame)
    seed_time = time.perf_counter() - t_seed
    seed_render, seed_physics = timers["render"], timers["physics"]
    print(
        f"seed phase: {opt.seed_steps * args.action_repeat} frames in {seed_time:.1f} s = "
        f"{opt.seed_steps * args.action_repeat / seed_time:.0f} frames/s "
        f"(render {1e3 * seed_render / opt.seed_steps:.1f} ms and physics "
        f"{1e3 * seed_physics / opt.seed_steps:.1f} ms per agent step)"
    )
    for k in timers:
        timers[k] = 0.0

    # burn-in: one update outside the timing (allocations, first-call overheads)
    data = rb.sample(args.batch_size, device)
    update_actor(update_critic(data, 1.0)[0], data, None, 1.0)
    t_phase = time.perf_counter()
    for step in range(opt.updates * args.update_every_steps):
        t = time.perf_counter()
        drq.set_mode(nets.encoder, "E")
        drq.set_mode(nets.actor, "E")
        with torch.no_grad():
            action = drq.noisy_action(nets.actor(nets.encoder(drq.obs_tensor(obs, device))), 1.0, None)[0].cpu().numpy()
        timers["act"] += time.perf_counter() - t
        obs, reward, discount, last = env_step(action)
        rb.add(env.frame, action, reward, discount, last)
        if last:
            obs = env.reset()
            rb.add_first(env.frame)
        if step % args.update_every_steps == 0:
            t = time.perf_counter()
            data = rb.sample(args.batch_size, device)
            timers["replay sample"] += time.perf_counter() - t
            # main's update, a timer around each step; .item() waits for the device before the clock is read
            t = time.perf_counter()
            h, metrics = update_critic(data, 1.0)
            metrics["losses/qf_loss"].item()
            timers["update: critic step (+ encoder)"] += time.perf_counter() - t
            t = time.perf_counter()
            update_actor(h, data, None, 1.0)["losses/actor_loss"].item()
            drq.update_target(nets.critic, nets.critic_target, args.tau, args.target_norm_stats)
            timers["update: actor step + target"] += time.perf_counter() - t
    phase = time.perf_counter() - t_phase
    frames = opt.updates * args.update_every_steps * args.action_repeat
    print(
        f"update phase on {device} ({torch.get_num_threads()} threads): "
        f"{frames} frames, {opt.updates} updates of batch {args.batch_size} "
        f"in {phase:.1f} s = {frames / phase:.2f} frames/s, {opt.updates / phase:.2f} updates/s"
    )
    for name, seconds in timers.items():
        print(f"  {name:36s} {seconds:8.2f} s  {100 * seconds / phase:5.1f} %")
    other = phase - sum(timers.values())
    print(f"  {'other':36s} {other:8.2f} s  {100 * other / phase:5.1f} %")

    # the ring never wrapped: slot i holds frame i, and each non-first frame is one transition
    frame_bytes = 3 * 84 * 84
    transitions = int((rb.episode_start[: rb.written] != np.arange(rb.written)).sum())
    used = rb.nbytes / rb.capacity * rb.written
    print(
        f"replay: {used / transitions:.0f} bytes per stored transition over {transitions} transitions "
        f"({used / transitions / frame_bytes:.3f}x one 3x84x84 uint8 frame of {frame_bytes} B); "
        f"at --buffer-size 1000000 the buffer needs {rb.nbytes / rb.capacity * 1e6 / 2**30:.1f} GiB"
    )
    env.close()


if __name__ == "__main__":
    main(tyro.cli(Options))
