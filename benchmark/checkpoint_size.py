"""Size on disk and write time of a checkpoint with 100k stored transitions (issue: checkpoints).

    python benchmark/checkpoint_size.py sac      # SAC on Humanoid-v4, default networks
    python benchmark/checkpoint_size.py drqv2    # DrQ-v2 (default networks), 100k stored 3x84x84 frames

Collecting 100k real transitions takes hours on a CPU, so the replay buffer is filled with random data
of the right shapes and dtypes (a checkpoint stores only the filled part, so only the count matters).
The optimizers take one zero-gradient step so that Adam's moments exist, as in a running training.
The checkpoint is written three times with the scripts' own `save_checkpoint` (temporary file, fsync,
rename) into a temporary folder next to this file, then read back once.
"""

import copy
import importlib.util
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
N = 100_000


def load(script: str):
    spec = importlib.util.spec_from_file_location(script[:-3], ROOT / script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def populate_adam(*optimizers: torch.optim.Optimizer) -> None:
    for opt in optimizers:
        for group in opt.param_groups:
            for p in group["params"]:
                p.grad = torch.zeros_like(p)
        opt.step()


def sac_objects():
    m = load("sac_mabn.py")
    args = m.Args(env_id="Humanoid-v4")
    env, eval_env = m.make_env(args.env_id, 1), m.make_env(args.env_id, 2)
    actor = m.Actor(env, args.actor_hidden, m.norm_config(args, "bn"))
    qf = m.TwinCritic(env, args.critic_hidden, m.norm_config(args, "bn"))
    q_opt, a_opt = m.make_optimizer(qf.parameters(), args, 1e-3), m.make_optimizer(actor.parameters(), args, 3e-4)
    log_alpha = torch.zeros((), requires_grad=True)
    alpha_opt = torch.optim.Adam([log_alpha])
    populate_adam(q_opt, a_opt, alpha_opt)
    obs_dim, act_dim = math.prod(env.observation_space.shape), math.prod(env.action_space.shape)
    rb = m.ReplayBuffer(args.buffer_size, obs_dim, act_dim, torch.device("cpu"))
    rb.obs[:N], rb.next_obs[:N] = torch.randn(N, obs_dim), torch.randn(N, obs_dim)
    rb.actions[:N], rb.rewards[:N], rb.terminations[:N] = torch.rand(N, act_dim), torch.randn(N), 0.0
    rb.pos = N
    objects = {"actor": actor, "qf": qf, "qf_target": copy.deepcopy(qf), "q_optimizer": q_opt, "actor_optimizer": a_opt}
    objects |= {"log_alpha": log_alpha, "alpha_optimizer": alpha_opt, "buffer": rb}
    return m, args, objects, m.env_generators(env, eval_env), f"SAC Humanoid-v4 (obs {obs_dim}, actions {act_dim})"


def drqv2_objects():
    m = load("drqv2_mabn.py")
    args = m.Args(env_id="cartpole_swingup")
    env = m.PixelEnv(args.env_id, 1, args.frame_stack, args.action_repeat)
    eval_env = m.PixelEnv(args.env_id, 2, args.frame_stack, args.action_repeat)
    nets = m.make_nets(env.obs_shape, env.act_dim, args, torch.device("cpu"))
    opts = m.Optimizers(
        *(m.make_optimizer(getattr(nets, name).parameters(), args, 1e-4) for name in m.Optimizers._fields)
    )
    populate_adam(*opts)
    rb = m.FrameReplayBuffer(args.buffer_size, (3, 84, 84), env.act_dim, args.frame_stack, args.n_step, args.gamma, 1)
    rng = np.random.default_rng(0)
    rb.frames[:N] = torch.from_numpy(rng.integers(0, 256, (N, 3, 84, 84), dtype=np.uint8))
    rb.actions[:N] = rng.random((N, env.act_dim))
    rb.written = N
    objects = nets._asdict() | {f"{k}_optimizer": o for k, o in opts._asdict().items()} | {"buffer": rb}
    return m, args, objects, m.env_generators(env, eval_env, rb), "DrQ-v2 (default networks), 3x84x84 uint8 frames"


def main() -> None:
    which = sys.argv[1] if len(sys.argv) > 1 else "sac"
    m, args, objects, generators, label = {"sac": sac_objects, "drqv2": drqv2_objects}[which]()
    out = tempfile.mkdtemp(dir=Path(__file__).parent)
    try:
        times = []
        for i in range(3):
            t = time.perf_counter()
            path = m.save_checkpoint(out, N + i, args, objects, generators, {"summary": {}, "metrics": {}, "clock": {}})
            times.append(time.perf_counter() - t)
        t = time.perf_counter()
        m.read_checkpoint(path)
        read_s = time.perf_counter() - t
        params = sum(p.numel() for o in objects.values() if isinstance(o, torch.nn.Module) for p in o.parameters())
        print(f"{label}, {N} stored transitions, {params} network parameters")
        writes = ", ".join(f"{x:.2f}" for x in times)
        print(f"checkpoint {os.path.getsize(path) / 2**20:.1f} MiB; write {writes} s; read {read_s:.2f} s")
    finally:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
