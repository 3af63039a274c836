"""Tests of drqv2_mabn.py: per-step BN modes, the frame replay buffer, random shifts, every target and loss against
an independent computation, the Q bias (the authors' rule), the training loop on a fake env (schedule, storage, acting,
SIGTERM during an evaluation), the real pixel envs (quadruped's camera 2, the composer task reach_duplo) with
checkpoint and resume, and the CLI. Each test added for issue 10 names the one-line bug it catches."""

import copy
import importlib.util
import itertools
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import SECTION_6_TAGS, scalar_tags

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "drqv2_mabn.py"
OBS_SHAPE = (9, 16, 16)  # a stack of three 16x16 RGB frames: the encoder's output is 32x1x1
ACT_DIM = 2


@pytest.fixture(scope="module")
def drq():
    spec = importlib.util.spec_from_file_location("drqv2_mabn", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    # tiny networks run 10-30x faster on one thread than on two busy cores
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield module
    torch.set_num_threads(threads)


def tiny_args(drq, **kw):
    base = dict(batch_size=8, feature_dim=6, actor_hidden=(8, 8), critic_hidden=(8, 8), env_id="cartpole_swingup")
    return drq.Args(**(base | kw))


def tiny_batch(drq, n=8):
    return drq.Batch(
        torch.randint(0, 256, (n, *OBS_SHAPE), dtype=torch.uint8),
        torch.rand(n, ACT_DIM) * 2 - 1,
        torch.rand(n),
        torch.full((n,), 0.99**3),
        torch.randint(0, 256, (n, *OBS_SHAPE), dtype=torch.uint8),
    )


def tiny_setup(drq, args):
    torch.manual_seed(0)
    nets = drq.make_nets(OBS_SHAPE, ACT_DIM, args, torch.device("cpu"))
    optimizers = drq.Optimizers(
        *(torch.optim.Adam(getattr(nets, name).parameters(), lr=1e-3) for name in drq.Optimizers._fields)
    )
    return nets, optimizers


def one_update(drq, data, buffer_x, nets, std, optimizers, args):
    """One update as main runs it: the critic step, the actor step on the critic step's features, the target step."""
    update_critic, update_actor = drq.update_steps(nets, optimizers, args)
    h, metrics = update_critic(data, std)
    metrics |= update_actor(h, data, buffer_x, std)
    drq.update_target(nets.critic, nets.critic_target, args.tau, args.target_norm_stats)
    return metrics


def norm_layers(drq, net):
    return [m for m in net.modules() if isinstance(m, drq.MemberBatchNorm)]


def record_passes(drq, nets):
    """Per network, one (training flag, running stats moved) pair per norm-layer forward."""
    log = {"actor": [], "critic": [], "critic_target": []}
    handles = []
    for name in log:
        for layer in norm_layers(drq, getattr(nets, name)):

            def pre(mod, inp, name=name):
                mod._before = mod.running_mean.clone()

            def post(mod, inp, out, name=name):
                log[name].append((mod.training, not torch.equal(mod._before, mod.running_mean)))

            handles += [layer.register_forward_pre_hook(pre), layer.register_forward_hook(post)]
    return log, handles


@pytest.mark.parametrize("norm", ["bn", "brn"])
def test_every_mode_combination_runs_each_step_in_its_mode(drq, norm):
    for actor_modes, critic_modes in itertools.product(drq.ActorModes.__args__, drq.CriticModes.__args__):
        args = tiny_args(
            drq,
            actor_modes=actor_modes,
            critic_modes=critic_modes,
            actor_norm=norm,
            critic_norm=norm,
            brn_warmup_steps=0,
        )
        nets, optimizers = tiny_setup(drq, args)
        log, handles = record_passes(drq, nets)
        one_update(drq, tiny_batch(drq), None, nets, 0.5, optimizers, args)
        for h in handles:
            h.remove()
        # the update's order: Actor-II, Critic-III, Critic-II, then Actor-I, Critic-I; two hidden norm layers per pass
        expected = {
            "actor": [actor_modes[1]] * 2 + [actor_modes[0]] * 2,
            "critic": [critic_modes[1]] * 2 + [critic_modes[0]] * 2,
            "critic_target": [critic_modes[2]] * 2,
        }
        for name, letters in expected.items():
            flags = [letter == "T" for letter in letters]
            assert [t for t, _ in log[name]] == flags, (actor_modes, critic_modes, name)
            assert [moved for _, moved in log[name]] == flags, (actor_modes, critic_modes, name)


def test_encoder_is_in_train_mode_during_updates_and_eval_mode_when_acting(drq):
    args = tiny_args(drq, encoder_norm="bn")
    nets, optimizers = tiny_setup(drq, args)
    flags = []
    for m in nets.encoder.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.register_forward_hook(lambda mod, i, o: flags.append(mod.training))
    one_update(drq, tiny_batch(drq), None, nets, 0.5, optimizers, args)
    assert flags and all(flags)  # both encoder passes (s_t, s_{t+1}), every BatchNorm2d in T
    stats = [b.clone() for b in drq.norm_buffers(nets.encoder)]
    flags.clear()
    drq.set_mode(nets.encoder, "E")
    with torch.no_grad():
        nets.encoder(tiny_batch(drq, 1).obs)
    assert flags and not any(flags)
    assert all(torch.equal(a, b) for a, b in zip(stats, drq.norm_buffers(nets.encoder), strict=True))


def test_actor_step_leaves_critic_and_encoder_untouched_and_mixed_rows_only_shape_statistics(drq):
    args = tiny_args(drq, critic_modes="TTT", critic_i_mix_ratio=2)
    nets, optimizers = tiny_setup(drq, args)
    data, mix = tiny_batch(drq), tiny_batch(drq, 4)
    update_critic, update_actor = drq.update_steps(nets, optimizers, args)
    h, _ = update_critic(data, 0.5)
    critic_before = copy.deepcopy(nets.critic.state_dict())
    encoder_before = copy.deepcopy(nets.encoder.state_dict())
    actor_before = copy.deepcopy(nets.actor.state_dict())
    no_mix_critic = copy.deepcopy(nets.critic)
    for p in itertools.chain(nets.critic.parameters(), nets.encoder.parameters()):
        p.grad = None  # left over from the critic update
    metrics = update_actor(h, data, mix, 0.5)
    assert torch.isfinite(metrics["losses/actor_loss"])
    for p in itertools.chain(nets.critic.parameters(), nets.encoder.parameters()):
        assert p.grad is None  # no gradient reaches the critic or the encoder, mixed rows included
    after = nets.critic.state_dict()
    assert all(torch.equal(critic_before[k], after[k]) for k in critic_before if k.endswith(("weight", "bias")))
    assert all(torch.equal(encoder_before[k], v) for k, v in nets.encoder.state_dict().items())
    assert any(not torch.equal(actor_before[k], v) for k, v in nets.actor.state_dict().items())
    # Critic-I's batch statistics include the buffer rows: without them the running means move differently
    drq.set_mode(no_mix_critic, "T")
    with torch.no_grad():
        torch.manual_seed(1)
        no_mix_critic(h.detach(), nets.actor(h.detach()))
    moved_with_mix = [after[k] - critic_before[k] for k in critic_before if k.endswith("running_mean")]
    moved_without = [b - critic_before[k] for k, b in no_mix_critic.state_dict().items() if k.endswith("running_mean")]
    assert all(m.abs().sum() > 0 for m in moved_with_mix)
    assert any(not torch.allclose(a, b) for a, b in zip(moved_with_mix, moved_without, strict=True))


@pytest.mark.parametrize("how", ["frozen", "soft", "copy"])
def test_target_norm_stats(drq, how):
    args = tiny_args(drq, target_norm_stats=how)
    nets, _ = tiny_setup(drq, args)
    for b in drq.norm_buffers(nets.critic):
        b.copy_(torch.rand_like(b) + 2)
    old = [b.clone() for b in drq.norm_buffers(nets.critic_target)]
    old_params = [p.clone() for p in nets.critic_target.parameters()]
    online = drq.norm_buffers(nets.critic)
    drq.update_target(nets.critic, nets.critic_target, 0.25, how)
    new = drq.norm_buffers(nets.critic_target)
    want = {"frozen": old, "soft": [o + 0.25 * (b - o) for o, b in zip(old, online, strict=True)], "copy": online}[how]
    assert all(torch.allclose(n, w) for n, w in zip(new, want, strict=True))
    for p_old, p, q in zip(old_params, nets.critic_target.parameters(), nets.critic.parameters(), strict=True):
        assert torch.allclose(p, p_old + 0.25 * (q - p_old))  # parameters are always Polyak-averaged


# ---- the replay buffer against a brute-force reference ----

FRAME = (3, 2, 2)
GAMMA, NSTEP, STACK = 0.9, 3, 3


def make_episodes():
    """(length, ends_by_termination, still_open) of a hand-made sequence of episodes."""
    return [
        (5, False, False),
        (2, True, False),
        (1, False, False),
        (6, False, False),
        (4, True, False),
        (3, False, True),
    ]


def fill(drq, capacity):
    rb = drq.FrameReplayBuffer(capacity, FRAME, ACT_DIM, STACK, NSTEP, GAMMA, seed=0)
    episodes, fid = [], 0
    rng = np.random.default_rng(0)
    for length, terminal, still_open in make_episodes():
        ids, rewards, discounts, actions = [fid], [None], [None], [None]
        rb.add_first(np.full(FRAME, fid, np.uint8))
        fid += 1
        for t in range(1, length + 1):
            r, a = float(rng.normal()), rng.uniform(-1, 1, ACT_DIM).astype(np.float32)
            d = 0.0 if terminal and t == length else 1.0
            rb.add(np.full(FRAME, fid, np.uint8), a, r, d, last=t == length and not still_open)
            ids.append(fid)
            rewards.append(r)
            discounts.append(d)
            actions.append(a)
            fid += 1
        episodes.append(dict(ids=ids, rewards=rewards, discounts=discounts, actions=actions, open=still_open))
    return rb, episodes, fid


def reference(episodes, written, capacity):
    """Every sampleable transition, by the frame id it leads to: (obs ids, action, reward, discount, next obs ids)."""
    oldest, out = max(0, written - capacity), {}
    for ep in episodes:
        ids, length = ep["ids"], len(ep["ids"]) - 1
        for t in range(1, length + 1):
            stack = [ids[max(t - 1 - k, 0)] for k in range(STACK - 1, -1, -1)]
            if min(stack) < oldest:
                continue  # part of s_t was overwritten
            if ep["open"] and t + NSTEP - 1 > length:
                continue  # the window is not written yet
            steps = min(NSTEP, length - t + 1)
            reward, discount = 0.0, 1.0
            for k in range(steps):
                reward += discount * ep["rewards"][t + k]
                discount *= GAMMA * ep["discounts"][t + k]
            end = t + steps - 1
            next_stack = [ids[max(end - k, 0)] for k in range(STACK - 1, -1, -1)]
            out[ids[t]] = (stack, ep["actions"][t], reward, discount, next_stack)
    return out


@pytest.mark.parametrize("capacity", [100, 13])  # 13 < the 27 frames written: the ring wraps around
def test_replay_stacks_and_nstep_returns_match_brute_force(drq, capacity):
    rb, episodes, written = fill(drq, capacity)
    ref = reference(episodes, written, capacity)
    candidates = np.arange(-5, written + 5)
    valid = candidates[rb.valid(candidates)]
    assert sorted(valid.tolist()) == sorted(ref)
    obs, actions, rewards, discounts, next_obs = rb.gather(valid)
    for i, j in enumerate(valid):
        stack, action, reward, discount, next_stack = ref[int(j)]
        assert obs[i].reshape(STACK, -1)[:, 0].tolist() == stack
        assert next_obs[i].reshape(STACK, -1)[:, 0].tolist() == next_stack
        np.testing.assert_allclose(actions[i], action)
        assert rewards[i] == pytest.approx(reward, rel=1e-5)
        assert discounts[i] == pytest.approx(discount, rel=1e-5)
    # terminal windows stop the bootstrap, truncated ones keep gamma^k; both cases are in the sequence
    assert any(d == 0.0 for *_, d, _ in ref.values()) and any(d == pytest.approx(GAMMA) for *_, d, _ in ref.values())
    batch = rb.sample(256, torch.device("cpu"))
    assert batch.obs.shape == (256, 3 * STACK, 2, 2) and batch.obs.dtype == torch.uint8
    allowed = {tuple(v[0]) for v in ref.values()}
    assert {tuple(o.reshape(STACK, -1)[:, 0].tolist()) for o in batch.obs} <= allowed


def test_replay_memory_per_transition(drq):
    rb = drq.FrameReplayBuffer(1000, (3, 84, 84), 12, 3, 3, 0.99, seed=0)
    frame = 3 * 84 * 84
    per_transition = rb.nbytes / rb.capacity * (1 + 1 / 500)  # one extra first frame per 500-step DMC episode
    assert per_transition <= 1.1 * frame
    assert "GiB at capacity" in drq.describe_memory(rb)


def test_random_shift_is_a_per_sample_integer_shift(drq):
    torch.manual_seed(0)
    n, h = 64, 12
    img = torch.arange(n * h * h, dtype=torch.float32).reshape(n, 1, h, h)
    out = drq.random_shift(img)
    assert out.shape == img.shape and out.dtype == img.dtype
    u8 = drq.random_shift(torch.randint(0, 256, (5, 9, 84, 84), dtype=torch.uint8))
    assert u8.shape == (5, 9, 84, 84) and u8.dtype == torch.uint8
    padded = torch.nn.functional.pad(img, (4, 4, 4, 4), mode="replicate")
    shifts = []
    for i in range(n):
        found = [
            (dy, dx)
            for dy in range(9)
            for dx in range(9)
            if torch.equal(out[i], padded[i, :, dy : dy + h, dx : dx + h])
        ]
        assert len(found) == 1  # exactly one integer crop of the replicate-padded image
        shifts.append(found[0])
    assert len(set(shifts)) > 10  # drawn per sample


def shift_by_hand(obs: torch.Tensor, crops: torch.Tensor, pad: int = 4) -> torch.Tensor:
    """DrQ-v2's shift written out: replicate-pad each image by `pad`, then crop it back at (row, col) = crops[:, i]."""
    padded = torch.nn.functional.pad(obs.float(), (pad, pad, pad, pad), mode="replicate")
    h, w = obs.shape[-2:]
    return torch.stack([padded[i, :, dy : dy + h, dx : dx + w] for i, (dy, dx) in enumerate(crops[:, :, 0].T.tolist())])


def draw_crops(n: int) -> torch.Tensor:
    """The crop offsets random_shift draws for n images: per image an integer in [0, 2 * pad] along each axis."""
    return torch.randint(0, 9, (2, n, 1))


def test_encode_shifts_s_t_and_s_t1_each_by_its_own_random_crop(drq):
    # bugs caught: s_{t+1} encoded without its random shift while s_t keeps one (DrQ-v2 augments both,
    # independently); s_t not shifted; both encoded with one crop; s_{t+1} with gradient, or s_t without
    args = tiny_args(drq, encoder_norm="bn")  # T-mode batch statistics in the encoder as well
    nets, _ = tiny_setup(drq, args)
    data = tiny_batch(drq)
    encoder = copy.deepcopy(nets.encoder).train()
    torch.manual_seed(21)
    h, next_h = drq.encode(nets.encoder, data)
    torch.manual_seed(21)
    crops, next_crops = draw_crops(8), draw_crops(8)  # s_t's first, then s_{t+1}'s
    shifted, next_shifted = shift_by_hand(data.obs, crops), shift_by_hand(data.next_obs, next_crops)
    assert (crops != 4).any(0).all() and (next_crops != 4).any(0).all()  # every image moved ...
    assert (crops != next_crops).any(0).all()  # ... by a crop of its own in s_t and in s_{t+1}
    with torch.no_grad():
        torch.testing.assert_close(h, encoder(shifted))
        torch.testing.assert_close(next_h, encoder(next_shifted))
    assert h.requires_grad and not next_h.requires_grad  # the critic loss trains the encoder through s_t only


def test_critic_i_mixed_rows_are_shifted_frames_encoded_in_e(drq):
    # bugs caught: the buffer_x rows' frames fed to the encoder unshifted (every frame the critic trains on is
    # shifted); their features taken with the encoder in T (moving its statistics) or from s_{t+1}
    args = tiny_args(drq, critic_modes="TTT", critic_i_mix_ratio=2, stddev_clip=0.3, encoder_norm="bn")
    nets, optimizers = tiny_setup(drq, args)
    perturb(nets.encoder, 0.05)  # running statistics away from (0, 1): E differs from T
    h, _, data = repr_batch(drq, nets)
    mix = tiny_batch(drq, 4)
    actor, critic, encoder = (copy.deepcopy(n) for n in (nets.actor, nets.critic, nets.encoder))
    heads_inputs = []
    nets.critic.heads.register_forward_pre_hook(lambda mod, inp: heads_inputs.append(inp[0]))
    torch.manual_seed(12)
    drq.update_steps(nets, optimizers, args)[1](h.detach(), data, mix, 2.0)  # update_actor
    with torch.no_grad():
        actor.train()
        clipped_noise_action(actor(h), 2.0, 0.3, seed=12)  # Actor-I's noise: the draw before the mixed rows' crops
        crops = draw_crops(4)
        assert (crops != 4).any(0).all()
        want = torch.cat([critic.trunk(encoder.eval()(shift_by_hand(mix.obs, crops))), mix.actions], 1)
    (heads_input,) = heads_inputs
    torch.testing.assert_close(heads_input[8:], want)
    assert all(torch.equal(a, b) for a, b in zip(nets.encoder.buffers(), encoder.buffers(), strict=True))


def test_schedules(drq):
    assert drq.schedule("0.2", 10**6) == 0.2
    assert drq.schedule("linear(1.0,0.1,500000)", 0) == 1.0
    assert drq.schedule("linear(1.0, 0.1, 500000)", 250_000) == pytest.approx(0.55)
    assert drq.schedule("linear(1.0,0.1,500000)", 10**7) == pytest.approx(0.1)
    assert drq.schedule("step_linear(1.0,0.5,100,0.1,100)", 150) == pytest.approx(0.3)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(env_id="hopper_jump"), "valid ids are .*hopper_hop.*quadruped_run.*quadruped_walk.*reach_duplo"),
        (dict(stddev_schedule="cosine(1,0.1,5)"), "not a DrQ-v2 schedule"),
        (dict(stddev_schedule="linear(1.0,0.1,0)"), "with stds >= 0 and steps > 0"),
        (dict(stddev_schedule="-0.2"), "not a DrQ-v2 schedule"),
        (dict(stddev_schedule="step_linear(1.0,0.5,100,-0.1,100)"), "not a DrQ-v2 schedule"),
        (dict(learning_starts=5000, total_timesteps=4000), "must be below --total-timesteps"),
        # bug caught: a first update before any complete n-step window (a RuntimeError traceback after the
        # run dir exists)
        (dict(learning_starts=4, action_repeat=2, n_step=3), "fewer than --n-step 3"),
        (dict(critic_i_mix_ratio=2), "needs --critic-norm bn or brn and Critic-I in T mode"),
        (dict(critic_i_mix_ratio=-1), "--critic-i-mix-ratio must be >= 0"),
        (dict(batch_size=1), "too small"),
        (dict(batch_size=0, actor_norm="none", critic_norm="none"), "--batch-size must be positive"),
        (dict(buffer_size=5), "cannot hold one frame stack"),
        (dict(buffer_size=10**9, total_timesteps=10**10), "GiB of memory; lower --buffer-size"),
        (dict(actor_modes="TX"), "--actor-modes must be one of"),
        (dict(checkpoint_freq=-1), "--checkpoint-freq must be >= 0"),
        (dict(actor_hidden=(8, 0)), "--actor-hidden widths must be positive"),
        (dict(critic_hidden=(-1,)), "--critic-hidden widths must be positive"),
    ]
    + [
        (dict([(flag.replace("-", "_"), 0)]), f"--{flag} must be positive, got 0")
        for flag in (
            "total-timesteps",
            "eval-freq",
            "eval-episodes",
            "log-freq",
            "update-every-steps",
            "n-step",
            "frame-stack",
            "action-repeat",
            "feature-dim",
        )
    ]
    + [
        (dict([(flag.replace("-", "_"), value)]), rf"--{flag} must be in {re.escape(interval)}, got")
        for flag, value, interval in [
            ("seed", -1, "[0, inf)"),
            ("learning-starts", -1, "[0, inf)"),
            ("gamma", 1.01, "[0, 1]"),
            ("gamma", float("nan"), "[0, 1]"),
            ("tau", 0.0, "(0, 1]"),
            ("tau", 1.5, "(0, 1]"),
            ("policy-lr", 0.0, "(0, inf)"),
            ("q-lr", -1e-4, "(0, inf)"),
            ("stddev-clip", -0.1, "[0, inf)"),
            ("bn-momentum", 0.0, "(0, 1]"),
            ("bn-momentum", 1.1, "(0, 1]"),
            ("bn-eps", 0.0, "(0, inf)"),
            ("brn-warmup-steps", -1, "[0, inf)"),
            ("brn-rmax", 0.5, "[1, inf)"),
            ("brn-dmax", -1.0, "[0, inf)"),
        ]
    ],
)
def test_bad_input_is_refused(drq, change, message):
    # bug caught: any numeric flag whose range is not checked (a typo runs for hours, or dies with a traceback)
    with pytest.raises(drq.ConfigError, match=message):
        drq.check_args(tiny_args(drq, **change))


def test_cli_refuses_out_of_range_flags_in_one_sentence_before_making_a_run(tmp_path):
    # bug caught: a range refused with a traceback, or after the run directory was made
    for flag, value, sentence in (
        ("--gamma", "1.5", "--gamma must be in [0, 1], got 1.5."),
        ("--tau", "0", "--tau must be in (0, 1], got 0.0."),
    ):
        proc = run_cli(tmp_path, flag, value)
        assert proc.returncode == 1 and proc.stderr.strip() == f"error: {sentence}", proc.stderr[-2000:]
        assert not (tmp_path / "runs").exists()


def run_cli(tmp_path, *flags, gl="egl"):
    env = os.environ | {"MUJOCO_GL": gl, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, str(SCRIPT), *flags], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )


def test_cli_refuses_a_missing_gl_backend_in_one_sentence(tmp_path):
    no_gl = run_cli(tmp_path, gl="nonsense")
    assert no_gl.returncode != 0 and "set MUJOCO_GL=egl" in no_gl.stderr and "libegl1" in no_gl.stderr
    assert not (tmp_path / "runs").exists()  # refused before anything was built


def test_cli_smoke_cartpole(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # one 1000-frame episode; --action-repeat 20 keeps the rendering (the slow part on a CPU) to 50 frames per episode
    flags = "--env-id cartpole_swingup --total-timesteps 1000 --action-repeat 20 --learning-starts 600 --batch-size 4"
    flags += " --feature-dim 4 --actor-hidden 8 8 --critic-hidden 8 8 --eval-episodes 1 --log-freq 40 --buffer-size 3000 --capture-video"
    proc = run_cli(tmp_path, *flags.split())
    assert proc.returncode == 0, proc.stderr[-2000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert re.search(rf"run runs/{run_dir.name} on \w+; follow it with: tensorboard --logdir runs\n", proc.stdout)
    assert "replay buffer: 3000 frames" in proc.stdout and "frame 1000/1000  eval return" in proc.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps"] == 1000 and summary["updates"] > 5
    assert json.loads((run_dir / "config.json").read_text())["args"]["env_id"] == "cartpole_swingup"
    assert list((run_dir / "videos").glob("*.mp4"))
    events = EventAccumulator(str(run_dir))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    want = SECTION_6_TAGS
    assert want <= tags, want - tags
    assert len(events.Scalars("losses/qf_loss")) >= 2  # the log interval was reached more than once
    assert events.Scalars("charts/episodic_length")[0].value == 1000  # counted in frames


class FakePixelEnv:
    """PixelEnv's interface on random 16x16 frames, no rendering: episodes of `lengths` agent steps (in turn) that end
    by termination (discount 0) or truncation (discount 1, a time limit), with reward 0.1 * t + episode. It keeps what
    the agent saw and did: the observation each action was taken on, the actions, and an event log."""

    def __init__(self, lengths=(12,), terminate=(True,)):
        self.lengths, self.terminate = lengths, terminate
        self.episode, self.t, self.frame = -1, 0, np.zeros(OBS_SHAPE[-3:], np.uint8)
        self.seen, self.actions, self.log = [], [], []

    def _obs(self):
        self.obs = np.random.randint(0, 256, OBS_SHAPE, dtype=np.uint8)
        self.frame = self.obs[-3:]
        return self.obs

    def reset(self):
        self.episode, self.t = self.episode + 1, 0
        obs = self._obs()
        self.log.append(("reset", self.frame.copy()))
        return obs

    def step(self, action):
        assert action.shape == (ACT_DIM,) and np.all(np.abs(action) <= 1)
        self.seen.append(self.obs)
        self.actions.append(action.copy())
        self.t += 1
        length = self.lengths[self.episode % len(self.lengths)]
        end = self.t == length
        discount = 0.0 if end and self.terminate[self.episode % len(self.terminate)] else 1.0
        obs = self._obs()
        self.log.append(("step", self.frame.copy(), discount, end))
        return obs, 0.1 * self.t + self.episode, discount, end

    def close(self):
        pass


def test_evaluation_runs_in_eval_mode_and_moves_no_statistic(drq):
    # bugs caught: an evaluation (its acting or its Q bias) that moves a running statistic; a Q bias computed from no
    # Critic-I batch at all (Critic-I in T before the first update)
    args = tiny_args(drq, critic_modes="TTT", encoder_norm="bn", eval_episodes=2)
    nets, optimizers = tiny_setup(drq, args)
    result = drq.evaluate(nets, FakePixelEnv(), args, torch.device("cpu"))
    # episodes 0 and 1: +0, +12
    assert result["eval/episodic_return"] == pytest.approx(sum(0.1 * t for t in range(1, 13)) + 6)
    assert "diagnostics/q_bias_mean" not in result
    one_update(drq, tiny_batch(drq), None, nets, 0.5, optimizers, args)
    for net in nets:
        drq.set_mode(net, "T")
    before = [b.clone() for net in nets for b in drq.norm_buffers(net)]
    result = drq.evaluate(nets, FakePixelEnv(), args, torch.device("cpu"))
    after = [b for net in nets for b in drq.norm_buffers(net)]
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert np.isfinite(result["diagnostics/q_bias_mean"]) and np.isfinite(result["diagnostics/q_bias_std"])


# ---- every target and loss against an independent computation ----

GAMMA_TEST = 0.99
# per row: the n-step bootstrap weight the buffer gives: terminated inside the window (0), a window cut short by a
# truncation after 1 or 2 steps (gamma, gamma^2: truncation bootstraps), an ongoing full window (gamma^3)
DISCOUNTS = torch.tensor([0.0, GAMMA_TEST, GAMMA_TEST**2, GAMMA_TEST**3] * 2)


def perturb(net, scale=0.3):
    """Move every parameter and running statistic away from where it was (targets away from the online nets)."""
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * scale)
        for name, b in net.named_buffers():
            if name.endswith("running_mean"):
                b.add_(torch.randn_like(b) * scale)
            elif name.endswith("running_var"):
                b.mul_(1 + torch.rand_like(b))


def repr_batch(drq, nets, n=8):
    """Encoder features h, next h and a batch whose rewards and discounts mix terminated, truncated and ongoing rows."""
    torch.manual_seed(3)
    repr_dim = nets.encoder.repr_dim
    data = tiny_batch(drq, n)._replace(rewards=torch.randn(n), discounts=DISCOUNTS[:n].clone())
    return torch.randn(n, repr_dim, requires_grad=True), torch.randn(n, repr_dim), data


def clipped_noise_action(mu, std, clip, seed):
    """DrQ-v2's TruncatedNormal.sample(clip): mu + clip(N(0, std^2), -clip, clip), then into (-1, 1); the noise
    drawn from torch's RNG after manual_seed(seed), as the update draws it (randn_like: in mu's memory layout)."""
    torch.manual_seed(seed)
    noise = (torch.randn_like(mu) * std).clamp(-clip, clip)
    return (mu + noise).clamp(-1 + 1e-6, 1 - 1e-6)


@pytest.mark.parametrize("actor_modes, critic_modes", [("TT", "ETT"), ("ET", "TEE"), ("TE", "EET")])
def test_critic_target_and_loss_against_an_independent_computation(drq, actor_modes, critic_modes):
    # bugs caught: the bootstrap weight gamma instead of the buffer's n-step discount (terminated rows bootstrap,
    # truncated ones get gamma^3), max (or Q1 alone) instead of min of the target twins, Critic-III run on the online
    # critic instead of the target, Actor-II noise not clipped to --stddev-clip, the loss averaged over the twins
    # instead of summed, a pass in the wrong mode
    args = tiny_args(drq, actor_modes=actor_modes, critic_modes=critic_modes, gamma=GAMMA_TEST, stddev_clip=0.3)
    nets, optimizers = tiny_setup(drq, args)
    perturb(nets.critic_target)
    perturb(nets.critic, 0.05)  # online running statistics away from (0, 1) too, so that E differs from T
    h, next_h, data = repr_batch(drq, nets)
    actor, target, critic = (copy.deepcopy(n) for n in (nets.actor, nets.critic_target, nets.critic))
    std = 2.0  # most of the noise is clipped

    torch.manual_seed(11)
    _, metrics = drq.critic_loss(h, next_h, data, nets, std, args)

    with torch.no_grad():
        actor.train(actor_modes[1] == "T")
        mu = actor(next_h)
        next_a = clipped_noise_action(mu, std, 0.3, seed=11)
        target.train(critic_modes[2] == "T")
        q1_next, q2_next = target(next_h, next_a)
        y = data.rewards + data.discounts * torch.minimum(q1_next, q2_next)
    critic.train(critic_modes[1] == "T")
    q1, q2 = critic(h, data.actions)
    loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    torch.testing.assert_close(metrics["losses/qf_loss"], loss.detach())
    torch.testing.assert_close(metrics["losses/qf_values"], (q1 + q2).detach().mean() / 2)


@pytest.mark.parametrize("critic_modes, mix_ratio", [("TTT", 2), ("ETT", 0)])
def test_actor_loss_and_action_diagnostics_against_an_independent_computation(
    drq, monkeypatch, critic_modes, mix_ratio
):
    # bugs caught: the actor loss over the mixed-in buffer rows too, +Q or Q1 alone instead of -min Q, Actor-I noise not
    # clipped, a_mean_diff / a_var_diff over the policy's actions only (not Critic-I's whole batch), the Q-bias batch
    # (critic_i_batch) not the heads' input of this Critic-I pass
    monkeypatch.setattr(drq, "random_shift", lambda obs: obs)  # the mixed rows' features, reproducible
    args = tiny_args(drq, critic_modes=critic_modes, critic_i_mix_ratio=mix_ratio, stddev_clip=0.3)
    nets, optimizers = tiny_setup(drq, args)
    perturb(nets.critic, 0.05)
    h, _, data = repr_batch(drq, nets)
    h = h.detach()
    mix = tiny_batch(drq, 4) if mix_ratio else None
    actor, critic, encoder = (copy.deepcopy(n) for n in (nets.actor, nets.critic, nets.encoder))
    heads_inputs = []
    nets.critic.heads.register_forward_pre_hook(lambda mod, inp: heads_inputs.append(inp[0]))

    torch.manual_seed(12)
    metrics = drq.update_steps(nets, optimizers, args)[1](h, data, mix, 2.0)  # update_actor

    with torch.no_grad():
        actor.train()  # Actor-I in T (--actor-modes TT)
        a = clipped_noise_action(actor(h), 2.0, 0.3, seed=12)
        obs, actions = h, a
        if mix is not None:
            encoder.eval()
            obs, actions = torch.cat([h, encoder(mix.obs)]), torch.cat([a, mix.actions])
        critic.train(critic_modes[0] == "T")
        q1, q2 = critic(obs, actions)
        loss = -torch.minimum(q1, q2)[: len(h)].mean()
    torch.testing.assert_close(metrics["losses/actor_loss"], loss)
    mean_diff = torch.linalg.vector_norm(actions.mean(0) - data.actions.mean(0))
    var_diff = torch.linalg.vector_norm(actions.var(0) - data.actions.var(0))
    torch.testing.assert_close(metrics["diagnostics/a_mean_diff"], mean_diff)
    torch.testing.assert_close(metrics["diagnostics/a_var_diff"], var_diff)
    (heads_input,) = heads_inputs  # one Critic-I pass
    assert len(heads_input) == len(h) + (len(h) // mix_ratio if mix_ratio else 0)
    assert torch.equal(nets.critic.critic_i_batch, heads_input.detach())


def test_update_steps_the_encoder_by_the_critic_loss_only_and_the_target_critic_by_tau(drq, monkeypatch):
    # bugs caught: the encoder not stepped, or stepped by the actor's loss as well (features not detached for the
    # actor), the target critic (trunk included) moved by 1 - tau, or its running statistics left out under
    # --target-norm-stats soft (that main moves it after every update: the loop test below)
    monkeypatch.setattr(drq, "random_shift", lambda obs: obs)
    args = tiny_args(drq, tau=0.25, target_norm_stats="soft")
    nets, _ = tiny_setup(drq, args)
    perturb(nets.critic_target)
    lr = 0.1
    optimizers = drq.Optimizers(
        *(torch.optim.SGD(getattr(nets, name).parameters(), lr=lr) for name in drq.Optimizers._fields)
    )
    data = tiny_batch(drq)._replace(discounts=DISCOUNTS.clone())
    encoder, actor, critic, target = (copy.deepcopy(n) for n in nets)

    one_update(drq, data, None, nets, 0.0, optimizers, args)  # std 0: no noise to reproduce

    h = encoder(data.obs)  # the critic loss alone, through the encoder
    with torch.no_grad():
        next_h = encoder(data.next_obs)
        q_next = target(next_h, actor(next_h).clamp(-1 + 1e-6, 1 - 1e-6))
        y = data.rewards + data.discounts * q_next.min(0).values
    loss = (critic(h, data.actions) - y).square().mean(1).sum()
    grads = torch.autograd.grad(loss, list(encoder.parameters()))
    for p, p0, g in zip(nets.encoder.parameters(), encoder.parameters(), grads, strict=True):
        torch.testing.assert_close(p.grad, g)  # nothing from the actor's loss accumulated
        torch.testing.assert_close(p.detach(), p0.detach() - lr * g)
    online = dict(nets.critic.named_parameters()) | dict(nets.critic.named_buffers())
    old = dict(target.named_parameters()) | dict(target.named_buffers())
    for name, t in list(nets.critic_target.named_parameters()) + list(nets.critic_target.named_buffers()):
        if t.is_floating_point():
            torch.testing.assert_close(
                t, old[name].detach() + 0.25 * (online[name].detach() - old[name].detach()), msg=name
            )
    assert any(name.startswith("trunk") for name, _ in nets.critic_target.named_parameters())


def test_noisy_action_clips_the_noise_and_keeps_a_straight_through_gradient(drq):
    # bugs caught: noise not clipped to [-clip, clip], actions clamped into (-1, 1) without DrQ-v2's straight-through
    # gradient (a saturated action would give the actor no gradient)
    a = drq.noisy_action(torch.full((2000, 1), 0.5), 5.0, 0.3)
    assert (a - 0.5).abs().max() <= 0.3 + 1e-6 and (a - 0.5).abs().max() > 0.29
    mu = torch.full((2000, 1), 0.9, requires_grad=True)
    a = drq.noisy_action(mu, 5.0, 0.3)
    assert a.max() < 1 and (a > 1 - 1e-5).any()  # clamped at the bound ...
    a.sum().backward()
    assert torch.equal(mu.grad, torch.ones_like(mu))  # ... with the gradient of the unclamped sum
    wide = drq.noisy_action(torch.zeros(2000, 1), 5.0, None)  # acting: unclipped noise, clamped into (-1, 1)
    assert wide.abs().max() < 1 and (wide.abs() > 0.99).float().mean() > 0.5


# ---- the Q bias: the authors' rule (every state, Critic-I's statistics, shifted frames) ----


def q_from_captured_batch_stats(drq, critic, reference, x):
    """min_k Q_k(x) with each batch norm of the heads normalizing by the statistics a T pass on `reference`
    has, captured by hooks as the authors' cal_est_bias captures them, then applied as running statistics in
    eval mode (on a copy)."""
    heads = copy.deepcopy(critic.heads)
    layers, stats = norm_layers(drq, heads), {}

    def capture(mod, inp):
        flat = inp[0].reshape(-1, inp[0].shape[-1])  # [members * features, batch]
        stats[mod] = (flat.mean(1), flat.var(1, unbiased=False))

    handles = [layer.register_forward_pre_hook(capture) for layer in layers]
    with torch.no_grad():
        heads.train()
        heads(reference)
        for handle in handles:
            handle.remove()
        for layer in layers:
            layer.running_mean.copy_(stats[layer][0])
            layer.running_var.copy_(stats[layer][1])
        heads.eval()
        return heads(x)[..., 0].min(0).values


@pytest.mark.parametrize("critic_i", ["T", "E"])
def test_q_bias_over_every_state_with_critic_is_statistics_and_shifted_frames(drq, monkeypatch, critic_i):
    # bugs caught: Q taken with the evaluation states' own batch statistics (or the running ones while Critic-I is T, or
    # the last batch's while it is E), the evaluation frames not randomly shifted as the authors' cal_est_bias shifts
    # them (or shifted twice), states dropped (the old rule kept none of a 125-step truncated episode, as
    # reach_duplo's), returns not summed to the episode's end
    args = tiny_args(drq, critic_modes=critic_i + "TT", gamma=GAMMA_TEST, eval_episodes=2)
    nets, optimizers = tiny_setup(drq, args)
    one_update(drq, tiny_batch(drq), None, nets, 0.5, optimizers, args)  # a Critic-I pass: its batch is kept
    perturb(nets.critic, 0.05)  # running statistics far from the last batch's
    shifted = []
    real_shift = drq.random_shift

    def spy(obs):
        shifted.append((obs, real_shift(obs)))
        return shifted[-1][1]

    monkeypatch.setattr(drq, "random_shift", spy)
    env = FakePixelEnv(lengths=(7, 125), terminate=(True, False))  # terminated after 7 steps; truncated after 125
    result = drq.evaluate(nets, env, args, torch.device("cpu"))

    seen = torch.from_numpy(np.stack(env.seen))
    assert len(seen) == 7 + 125
    assert torch.equal(torch.cat([o for o, _ in shifted]), seen)  # each state the actor acted on, shifted once
    encoder, critic = copy.deepcopy(nets.encoder).eval(), copy.deepcopy(nets.critic)
    with torch.no_grad():
        x = torch.cat(
            [critic.trunk(encoder(torch.cat([s for _, s in shifted]))), torch.from_numpy(np.stack(env.actions))], 1
        )
    if critic_i == "T":
        q = q_from_captured_batch_stats(drq, critic, nets.critic.critic_i_batch, x)
    else:
        with torch.no_grad():
            q = critic.eval().heads(x)[..., 0].min(0).values
    returns = []
    for length, episode in ((7, 0), (125, 1)):
        rewards = [0.1 * t + episode for t in range(1, length + 1)]
        returns += [sum(GAMMA_TEST**k * r for k, r in enumerate(rewards[t:])) for t in range(length)]
    returns = np.array(returns)
    bias = (q.numpy() - returns) / (abs(returns.mean()) + 1e-3)
    assert result["diagnostics/q_bias_mean"] == pytest.approx(bias.mean(), rel=1e-4, abs=1e-5)
    assert result["diagnostics/q_bias_std"] == pytest.approx(bias.std(), rel=1e-4, abs=1e-5)


# ---- the training loop, on FakePixelEnv (no rendering) ----


class LoopEnv(FakePixelEnv):
    """FakePixelEnv built as main builds a PixelEnv: every instance is kept (the training env first, then the
    evaluation env), and `hook(env)` runs after each step. Training episodes: 5 agent steps ending by termination,
    then 4 ending by truncation, in turn."""

    made: list = []
    timeline: list = []  # (seed, "reset" or "step") of every env, in order
    hook = None

    def __init__(self, env_id, seed, frame_stack, action_repeat):
        super().__init__(lengths=(5, 4), terminate=(True, False))
        self.seed, self.obs_shape, self.act_dim, self.steps = seed, OBS_SHAPE, ACT_DIM, 0
        self.random = np.random.RandomState(seed)
        LoopEnv.made.append(self)

    def reset(self):
        LoopEnv.timeline.append((self.seed, "reset"))
        return super().reset()

    def step(self, action):
        LoopEnv.timeline.append((self.seed, "step"))
        out = super().step(action)
        self.steps += 1
        if LoopEnv.hook is not None:
            LoopEnv.hook(self)
        return out


@pytest.fixture
def loop(drq, monkeypatch, tmp_path):
    """main() on LoopEnv in a temporary directory; returns a function building tiny Args for it."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(drq, "PixelEnv", LoopEnv)
    monkeypatch.setattr(LoopEnv, "made", [])
    monkeypatch.setattr(LoopEnv, "timeline", [])
    monkeypatch.setattr(LoopEnv, "hook", None)

    def loop_args(**kw):
        base = dict(
            total_timesteps=40, learning_starts=8, action_repeat=2, buffer_size=200, eval_freq=1000, eval_episodes=1
        )
        return tiny_args(drq, **(base | dict(log_freq=8, checkpoint_freq=0, batch_size=4) | kw))

    return loop_args


def test_loop_reads_the_stddev_schedule_in_agent_steps_and_moves_the_target_after_every_update(drq, loop, monkeypatch):
    # bugs caught: the schedule read at the frame count (DrQ-v2 reads it in agent steps: twice as fast a decay with
    # --action-repeat 2), updates on the wrong agent steps, an update without its target step, the target moved by
    # another tau
    seen, targets = [], []
    real_steps, real_target = drq.update_steps, drq.update_target

    def update_steps(*args, **kwargs):
        update_critic, update_actor = real_steps(*args, **kwargs)

        def critic_step(data, std):
            seen.append((LoopEnv.made[0].steps - 1, std))  # the agent step just taken, and the std it updates with
            return update_critic(data, std)

        return critic_step, update_actor

    def update_target(online, target, tau, how):
        targets.append(tau)
        real_target(online, target, tau, how)

    monkeypatch.setattr(drq, "update_steps", update_steps)
    monkeypatch.setattr(drq, "update_target", update_target)
    summary = drq.main(loop(stddev_schedule="linear(1.0,0.1,40)", tau=0.05))
    assert summary["status"] == "completed" and summary["updates"] == len(seen) == len(targets) == 8
    # agent steps 4, 6, ..., 18: after 8 seed frames, every 2
    assert [step for step, _ in seen] == list(range(4, 20, 2))
    assert [std for _, std in seen] == pytest.approx([1.0 - 0.9 * step / 40 for step, _ in seen])
    assert targets == [0.05] * 8


def test_loop_stores_the_real_last_frame_and_bootstraps_through_truncation_only(drq, loop, monkeypatch):
    # bugs caught: the reset frame stored as a finished episode's last frame, a truncation stored as terminal (or a
    # termination as not terminal), a missing first frame after a reset
    calls, buffers = [], []
    real_add, real_first = drq.FrameReplayBuffer.add, drq.FrameReplayBuffer.add_first

    def add(rb, frame, action, reward, discount, last):
        calls.append(("step", frame.copy(), discount, last))
        real_add(rb, frame, action, reward, discount, last)

    def add_first(rb, frame):
        buffers.append(rb)
        calls.append(("reset", frame.copy()))
        real_first(rb, frame)

    monkeypatch.setattr(drq.FrameReplayBuffer, "add", add)
    monkeypatch.setattr(drq.FrameReplayBuffer, "add_first", add_first)
    assert drq.main(loop(total_timesteps=40, gamma=0.9))["status"] == "completed"
    log = LoopEnv.made[0].log
    assert len(calls) == len(log)
    for call, event in zip(calls, log, strict=True):
        assert call[0] == event[0] and np.array_equal(call[1], event[1]) and call[2:] == event[2:]
    rb = buffers[0]
    terminated = next(j for j, c in enumerate(calls) if c[0] == "step" and c[3] and c[2] == 0.0)
    truncated = next(j for j, c in enumerate(calls) if c[0] == "step" and c[3] and c[2] == 1.0)
    _, _, _, discounts, next_obs = rb.gather(np.array([terminated, truncated]))
    assert discounts.tolist() == pytest.approx([0.0, 0.9])  # the last step of each: no bootstrap, then gamma^1
    assert np.array_equal(next_obs[1, -3:], log[truncated][1])  # bootstraps from the real last frame


def test_acting_in_the_loop_moves_no_running_statistic(drq, loop, monkeypatch):
    # bug caught: acting with the encoder (or actor) left in the T mode of the last update: a batch of one moves its
    # running statistics (BatchNorm2d) or cannot be normalized at all (BatchNorm1d)
    passes = []
    real_make_nets = drq.make_nets

    def before(mod, inp):
        mod.before = mod.running_mean.clone()

    def after(mod, inp, out):
        batch = inp[0].shape[0] if inp[0].dim() == 4 else inp[0].shape[-1]  # BatchNorm2d: [B, C, H, W]; ours: [E, F, B]
        if batch == 1:
            passes.append((mod.training, not torch.equal(mod.before, mod.running_mean)))

    def make_nets(*args):
        nets = real_make_nets(*args)
        for m in (m for net in nets for m in net.modules()):
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.register_forward_pre_hook(before)
                m.register_forward_hook(after)
        return nets

    monkeypatch.setattr(drq, "make_nets", make_nets)
    assert drq.main(loop(total_timesteps=24, encoder_norm="bn"))["status"] == "completed"
    assert len(passes) > 40  # acting after the seed frames (and the evaluation): encoder and actor layers, batch of one
    assert passes == [(False, False)] * len(passes)


def test_loop_acts_on_the_unshifted_frame_with_unclipped_noise_of_the_schedules_std(drq, loop, monkeypatch):
    # bugs caught: acting without exploration noise, with the Actor-I/II clip (--stddev-clip) on its noise (DrQ-v2
    # acts with clip=None), with another std than the schedule's, without the clamp into (-1, 1), or on a randomly
    # shifted frame (only updates and the Q bias shift)
    acted, seen = [], []
    real_make_nets = drq.make_nets

    def make_nets(*args):
        nets = real_make_nets(*args)
        # acting (and, after the last step, evaluating) runs the networks on one frame; the noise follows the actor
        nets.encoder.register_forward_pre_hook(
            lambda mod, inp: seen.append(inp[0].clone()) if len(inp[0]) == 1 else None
        )
        nets.actor.register_forward_hook(
            lambda mod, inp, out: acted.append((out.clone(), torch.get_rng_state())) if len(out) == 1 else None
        )
        return nets

    monkeypatch.setattr(drq, "make_nets", make_nets)
    assert drq.main(loop(stddev_schedule="0.8", stddev_clip=0.3))["status"] == "completed"
    train = LoopEnv.made[0]
    assert len(train.actions) == 20  # 40 frames, action repeat 2; agent steps 0-3 are the seed steps (8 frames)
    expected, noises = [], []
    for out, rng in acted[:16]:
        with torch.random.fork_rng():
            torch.set_rng_state(rng)
            noise = 0.8 * torch.randn_like(out)
        noises.append(noise)
        expected.append((out + noise).clamp(-1 + 1e-6, 1 - 1e-6)[0].numpy())
    np.testing.assert_allclose(np.array(train.actions[4:]), np.array(expected), rtol=1e-6)
    for frame, obs in zip(seen[:16], train.seen[4:], strict=True):
        assert torch.equal(frame, torch.from_numpy(obs)[None])
    noises, expected = torch.cat(noises), np.array(expected)
    assert (noises.abs() > 0.3).any() and (np.abs(expected) > 1 - 1e-5).any()  # a clip would move some; the clamp does


def test_main_steps_encoder_and_critic_at_q_lr_and_the_actor_at_policy_lr(drq, loop, monkeypatch):
    # bugs caught: the encoder's optimizer on --policy-lr (the critic loss trains it, at the critic's rate), the
    # critic's on --policy-lr or the actor's on --q-lr (equal at the defaults, so set apart here); an optimizer given
    # another network's parameters; make_optimizer's SGD ignoring its lr
    seen = {}
    real_steps = drq.update_steps

    def update_steps(nets, optimizers, *rest, **kwargs):
        seen.update(nets=nets, optimizers=optimizers)
        return real_steps(nets, optimizers, *rest, **kwargs)

    monkeypatch.setattr(drq, "update_steps", update_steps)
    assert drq.main(loop(total_timesteps=12, policy_lr=2e-4, q_lr=5e-4))["status"] == "completed"
    nets, optimizers = seen["nets"], seen["optimizers"]
    assert sorted(optimizers._fields) == ["actor", "critic", "encoder"]
    for name, lr in (("encoder", 5e-4), ("critic", 5e-4), ("actor", 2e-4)):
        (group,) = getattr(optimizers, name).param_groups
        assert isinstance(getattr(optimizers, name), torch.optim.Adam) and group["lr"] == lr, name
        assert [id(p) for p in group["params"]] == [id(p) for p in getattr(nets, name).parameters()], name
    sgd = drq.make_optimizer([torch.zeros(1, requires_grad=True)], tiny_args(drq, optimizer="sgd"), 0.05)
    assert isinstance(sgd, torch.optim.SGD) and sgd.param_groups[0]["lr"] == 0.05


def test_sigterm_during_evaluation_stops_at_the_episode_boundary_and_the_resumed_run_evaluates_first(drq, loop):
    # bugs caught: an evaluation that plays on to its last episode after SIGTERM, one cut short but logged as if whole,
    # eval_due not saved in the checkpoint (the resumed run skips the evaluation)
    def sigterm_in_first_evaluation(env):
        if env.seed >= 10_000 and env.episode == 0 and env.t == 2 and len(LoopEnv.made) == 2:
            os.kill(os.getpid(), signal.SIGTERM)

    LoopEnv.hook = sigterm_in_first_evaluation
    args = loop(total_timesteps=32, eval_freq=16, eval_episodes=3, checkpoint_freq=8)
    first = drq.main(args)
    train, evaluation = LoopEnv.made
    assert first["status"] == "interrupted" and first["steps"] == 16
    # the episode in progress played to its end, and no other started
    assert (
        sum(e[0] == "reset" for e in evaluation.log) == 1 and evaluation.log[-1][0] == "step" and evaluation.log[-1][3]
    )
    run_dir = Path(first["run_dir"])
    ckpt = torch.load(run_dir / "checkpoints" / "step_16.pt", weights_only=False)
    assert ckpt["loop"]["eval_due"] is True
    assert "eval/episodic_return" not in scalar_tags(run_dir)
    LoopEnv.timeline.clear()
    done = drq.main(drq.Args(resume=str(run_dir)))
    assert done["status"] == "completed" and done["steps"] == 32
    # the resumed run evaluates first, 3 whole episodes, before its first training step; then again at the end
    first_train_step = LoopEnv.timeline.index((train.seed, "step"))
    assert LoopEnv.timeline[:first_train_step].count((evaluation.seed, "reset")) == 3
    assert LoopEnv.timeline.count((evaluation.seed, "reset")) == 6
    assert [s for s, _ in scalar_tags(run_dir)["eval/episodic_return"]] == [14, 30]


# ---- the real pixel environments: quadruped's camera 2, the composer task reach_duplo (its resets are slow) ----


@pytest.mark.parametrize("env_id", ["quadruped_run", "reach_duplo"])
def test_pixel_env_frames_actions_and_the_rng_a_checkpoint_saves(drq, env_id, monkeypatch):
    # bugs caught: quadruped rendered from camera 0 (DrQ-v2 zooms in with camera 2), reach_duplo's frame not its
    # front_close camera, actions not rescaled from [-1, 1] to the task's bounds, rewards not summed over the repeat,
    # the first stack not the first frame three times; the RNG a checkpoint saves not the one that draws the episodes
    # (a composer task has no task.random: the run died at its first checkpoint)
    env = drq.PixelEnv(env_id, 3, 3, 2)
    steps, real_reset, real_step = [], env.env.reset, env.env.step
    monkeypatch.setattr(env.env, "reset", lambda: steps.append(("reset", real_reset())) or steps[-1][1])
    monkeypatch.setattr(env.env, "step", lambda a: steps.append((a, real_step(a))) or steps[-1][1])

    def frame(time_step):
        if env_id == "reach_duplo":
            return time_step.observation["front_close"][0].transpose(2, 0, 1)
        return env.env.physics.render(84, 84, camera_id=2).transpose(2, 0, 1)

    generator = drq.env_generators(env, env, drq.FrameReplayBuffer(10, (3, 2, 2), 1, 3, 3, 0.99, 0))["env"]
    state = generator.get_state()
    obs = env.reset()
    first = frame(steps[-1][1])
    assert obs.shape == (9, 84, 84) and obs.dtype == np.uint8
    assert np.array_equal(obs, np.concatenate([first] * 3))
    action = np.linspace(-1, 1, env.act_dim).astype(np.float32)
    obs, reward, discount, last = env.step(action)
    spec = env.env.action_spec()
    assert len(steps) == 3 and all(
        np.allclose(a, spec.minimum + (action + 1) / 2 * (spec.maximum - spec.minimum)) for a, _ in steps[1:]
    )
    assert reward == pytest.approx(steps[1][1].reward + steps[2][1].reward) and discount == 1.0 and not last
    assert np.array_equal(obs, np.concatenate([first, first, frame(steps[-1][1])]))
    # a new episode differs; the saved RNG state, restored, draws the first one again
    assert not np.array_equal(env.reset()[-3:], first)
    generator.set_state(state)
    assert np.array_equal(env.reset()[-3:], first)


def reused_envs(pixel_env, eval_steps: int):
    """A PixelEnv factory for main() that builds each env once and hands it to later runs too (building and first
    resetting a composer task takes seconds), and gives the evaluation env (main seeds it with --seed + 10000) episodes
    of `eval_steps` agent steps, a time limit as the task's own: an evaluation plays whole episodes, and rendering is
    the slow part on a CPU. Returns the factory and the envs it built (close them at the end)."""
    built = {}

    def make(env_id, seed, frame_stack, action_repeat):
        key = (env_id, seed, frame_stack, action_repeat)
        if key not in built:
            env = built[key] = pixel_env(env_id, seed, frame_stack, action_repeat)
            env.close = lambda: None  # main closes its envs; the next run reuses them
            if seed >= 10_000 and hasattr(env.env, "_time_limit"):  # a composer environment: a limit on physics time
                env.env._time_limit = (eval_steps * action_repeat - 0.5) * env.env.control_timestep()
            elif seed >= 10_000:
                env.env._step_limit = eval_steps * action_repeat
        return built[key]

    return make, built


@pytest.mark.parametrize("env_id", ["quadruped_run", "reach_duplo"])
def test_checkpoint_and_resume_on_quadruped_and_the_composer_task(drq, env_id, monkeypatch, tmp_path):
    # bug caught: env_generators reading env.env.task.random, which a composer task (reach_duplo) lacks: the run died
    # at its first checkpoint; a resume that cannot load the saved RNG back
    monkeypatch.chdir(tmp_path)
    make, built = reused_envs(drq.PixelEnv, 2)
    monkeypatch.setattr(drq, "PixelEnv", make)
    flags = dict(
        env_id=env_id, action_repeat=1, learning_starts=2, batch_size=2, n_step=1, buffer_size=50, eval_episodes=1
    )
    flags |= dict(feature_dim=4, actor_hidden=(8,), critic_hidden=(8,))
    first = drq.main(drq.Args(**flags, total_timesteps=4, checkpoint_freq=2, eval_freq=100, log_freq=1))
    assert first["status"] == "completed" and first["updates"] == 1
    checkpoints = drq.checkpoint_files(os.path.join(first["run_dir"], "checkpoints"))
    assert [Path(c).name for c in checkpoints] == ["step_2.pt", "step_4.pt"]
    saved = torch.load(checkpoints[-1], weights_only=False)["rng"]["generators"]
    for env in built.values():  # the resumed run must put the saved states back
        env.random.seed(12345)
    restored = {}
    real_restore = drq.restore_checkpoint

    def restore(ckpt, objects, generators):
        loop = real_restore(ckpt, objects, generators)
        restored.update({name: generators[name].get_state() for name in ("env", "eval_env")})
        return loop

    monkeypatch.setattr(drq, "restore_checkpoint", restore)
    done = drq.main(drq.Args(resume=first["run_dir"], total_timesteps=6))
    assert done["status"] == "completed" and done["steps"] == 6 and done["updates"] == 2
    for name, state in restored.items():
        assert state[0] == saved[name][0] and np.array_equal(state[1], saved[name][1]) and state[2:] == saved[name][2:]
    for env in built.values():
        type(env).close(env)
