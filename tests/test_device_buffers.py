"""The frame replay buffers of drqv2_mabn.py and sdsac_mabn.py with their frames on a device (issue 12, target 4):
where main puts them (buffer_device, with a stand-in for torch.cuda.mem_get_info), the batches of the tensor path
(the frames a CPU tensor) against references written out here and against the previous numpy buffer's RNG use for
a fixed seed, the other-device branches run with "meta" tensors, memory per slot, and a buffer's checkpoint round
trip. The check that needs CUDA (the GPU batches equal the CPU ones and sampling never syncs) is in gpu_checks/."""

import inspect
import io

import numpy as np
import pytest
import torch
from conftest import load_script

drq = load_script("drqv2_mabn.py")
sd = load_script("sdsac_mabn.py")
CPU, META = torch.device("cpu"), torch.device("meta")


def free_memory(free: int):
    """A stand-in for torch.cuda.mem_get_info: (free, total) bytes, refusing a non-CUDA device."""

    def mem_get_info(device):
        assert device.type == "cuda", device
        return free, 4 * free

    return mem_get_info


@pytest.mark.parametrize("module", [drq, sd], ids=["drqv2", "sdsac"])
def test_frames_go_on_the_gpu_only_when_half_its_free_memory_holds_them(module):
    # bugs caught: the frames put on the GPU whatever its free memory (or compared with its total memory, or with all
    # of the free memory: no room left for the networks' activations), a CPU run asking CUDA for its memory, the host
    # chosen for a buffer that fits
    cuda = torch.device("cuda")
    assert module.buffer_device(10**9, cuda, free_memory(2 * 10**9)) == cuda
    assert module.buffer_device(10**9 + 1, cuda, free_memory(2 * 10**9)) == CPU
    assert module.buffer_device(10**9, cuda, free_memory(10**9)) == CPU  # all of the free memory is not enough
    assert module.buffer_device(1, CPU, free_memory(0)) == CPU  # the stand-in asserts if it is asked


def test_the_placement_and_copy_helpers_are_the_same_in_both_scripts():
    # bug caught: a fix to one script's buffer_device or to_device (the share, a pinned copy) not made in the other
    for name in ("buffer_device", "to_device"):
        assert inspect.getsource(getattr(drq, name)) == inspect.getsource(getattr(sd, name)), name
    assert drq.GPU_BUFFER_SHARE == sd.GPU_BUFFER_SHARE


# ---- DrQ-v2: transition j leads to frame j; its stacks and n-step window never cross an episode's start ----

FRAME = (3, 4, 5)  # H != W: a swapped reshape shows
STACK, NSTEP, GAMMA, ACT = 3, 3, 0.9, 2
# (length, how it ends): episodes shorter than the stack, terminations, truncations, one still running
DRQ_EPISODES = [
    (5, "truncated"),
    (1, "terminated"),
    (2, "truncated"),
    (4, "truncated"),
    (7, "terminated"),
    (1, "truncated"),
    (2, "terminated"),
    (6, "open"),
]


def fill_drq(capacity: int, storage: torch.device = CPU, seed: int = 3):
    """A buffer and the log of what went in: frames[j] and, for each transition j, (episode start, action, reward,
    env discount)."""
    rb = drq.FrameReplayBuffer(capacity, FRAME, ACT, STACK, NSTEP, GAMMA, seed, storage)
    rng = np.random.default_rng(0)
    frames, steps, open_start = [], {}, None
    for length, end in DRQ_EPISODES:
        start = len(frames)
        frames.append(rng.integers(0, 256, FRAME, dtype=np.uint8))
        rb.add_first(frames[-1])
        for t in range(1, length + 1):
            a, r = rng.uniform(-1, 1, ACT).astype(np.float32), float(rng.normal())
            d = 0.0 if end == "terminated" and t == length else 1.0
            frames.append(rng.integers(0, 256, FRAME, dtype=np.uint8))
            rb.add(frames[-1], a, r, d, last=t == length and end != "open")
            steps[len(frames) - 1] = (start, a, r, d)
        open_start = start if end == "open" else None
    return rb, frames, steps, open_start


def drq_reference(frames, steps, open_start, capacity):
    """Every sampleable transition j: (obs, action, n-step reward, bootstrap discount, next obs), written out."""
    written = len(frames)
    oldest, out = max(0, written - capacity), {}

    def stack(end, start):
        return np.concatenate([frames[max(end - k, start)] for k in range(STACK - 1, -1, -1)])

    for j, (start, action, _, _) in steps.items():
        if j < oldest or max(start, j - STACK) < oldest or (start == open_start and j + NSTEP - 1 >= written):
            continue  # overwritten, part of s_t overwritten, or the window not written yet
        reward, discount, last = 0.0, 1.0, j
        for k in range(NSTEP):
            if j + k >= written or steps.get(j + k, (None,))[0] != start:
                break  # the episode ended (or the next step is not collected yet)
            reward += discount * steps[j + k][2]
            discount *= GAMMA * steps[j + k][3]
            last = j + k
        out[j] = (stack(j - 1, start), action, reward, discount, stack(last, start))
    return out


def numpy_buffer_draws(valid, oldest, written, n, rng):
    """The previous numpy buffer's sampling: uniform frame counts, rejected ones redrawn, from the same Generator."""
    j = rng.integers(oldest, written, n)
    while True:
        bad = ~np.isin(j, valid)
        if not bad.any():
            return j
        j[bad] = rng.integers(oldest, written, int(bad.sum()))


def assert_drq_batch(batch, ref, j):
    assert batch.obs.dtype == torch.uint8 and batch.obs.shape == (len(j), 3 * STACK, *FRAME[1:])
    for i, jj in enumerate(j.tolist()):
        obs, action, reward, discount, next_obs = ref[jj]
        np.testing.assert_array_equal(batch.obs[i].numpy(), obs)
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), next_obs)
        np.testing.assert_array_equal(batch.actions[i].numpy(), action)
        assert batch.rewards[i].item() == pytest.approx(reward, rel=1e-5, abs=1e-6)
        assert batch.discounts[i].item() == pytest.approx(discount, rel=1e-6)


@pytest.mark.parametrize("capacity", [100, 17])  # 17 < the 36 frames written: the ring wraps
def test_drqv2_tensor_buffer_draws_the_numpy_buffers_batches(capacity):
    # bugs caught: the obs stack ending at frame j instead of j - 1 (or the next stack one frame off), a stack that runs
    # across its episode's first frame into the previous episode, obs and next obs swapped, action / reward / discount
    # columns mixed up, a window that runs into the next episode, a different use of the sampling RNG than the numpy
    # buffer's (the same seed draws other batches), frames reshaped with H and W swapped
    rb, frames, steps, open_start = fill_drq(capacity)
    ref = drq_reference(frames, steps, open_start, capacity)
    assert any(d == 0.0 for *_, d, _ in ref.values()) and any(d == pytest.approx(GAMMA) for *_, d, _ in ref.values())
    written = len(frames)
    rng = np.random.default_rng(3)  # the buffer's seed
    valid = np.array(sorted(ref))
    for n in (64, 5):  # two batches: the RNG goes on as the numpy buffer's did
        j = numpy_buffer_draws(valid, max(0, written - capacity), written, n, rng)
        assert_drq_batch(rb.sample(n, CPU), ref, j)


# ---- SD-SAC: slot p holds a frame and the transition from it; an episode's last slot is only its final frame ----

SD_FRAME, SD_NSTEP, SD_STACK = (3, 5), 3, sd.FRAME_STACK


def fill_sd(size: int, storage: torch.device = CPU, device: torch.device = CPU):
    """A buffer and the log: frames by absolute slot, each episode's first slot, and the transitions in order as
    (slot, action, reward, terminated, ended, entropy)."""
    rb = sd.ReplayBuffer(size, SD_FRAME, SD_NSTEP, GAMMA, device, storage)
    rng = np.random.default_rng(1)
    frames, first, transitions = [], [], []
    lengths = [4, 1, 2, 6, 3, 1, 5, 7]
    for e, length in enumerate(lengths):
        frames.append(rng.integers(0, 256, SD_FRAME, dtype=np.uint8))
        first.append(len(frames) - 1)
        rb.start(frames[-1])
        for t in range(length):
            running = e == len(lengths) - 1
            ended = t == length - 1 and not running
            terminated = ended and e % 2 == 0
            a, r, ent = int(rng.integers(0, 4)), float(rng.normal()), float(rng.random())
            frames.append(rng.integers(0, 256, SD_FRAME, dtype=np.uint8))
            transitions.append((len(frames) - 2, a, r, terminated, ended, ent))
            rb.add(a, r, terminated, ended, ent, frames[-1])
    return rb, frames, first, transitions


def sd_reference(frames, first, transitions, size):
    """(k range [lo, hi) of the sampleable transitions, and per slot: obs, action, return, next obs, discount,
    entropy), written out."""
    written = len(frames)
    by_slot = {t[0]: t for t in transitions}
    episode_first = {}
    for f, nxt in zip(first, [*first[1:], written], strict=True):
        episode_first |= dict.fromkeys(range(f, nxt), f)

    def stack(p):
        return np.stack([frames[max(p - k, episode_first[p])] for k in range(SD_STACK - 1, -1, -1)])

    ks = [k for k, t in enumerate(transitions) if written - size + SD_STACK - 1 <= t[0] <= written - 1 - SD_NSTEP]
    out = {}
    for k in ks:
        slot, action, _, _, _, ent = transitions[k]
        ret, m = 0.0, 0
        while m < SD_NSTEP:
            _, _, r, terminated, ended, _ = by_slot[slot + m]
            ret += GAMMA**m * r
            m += 1
            if ended:
                break
        discount = GAMMA**m * (1 - by_slot[slot + m - 1][3])
        out[slot] = (stack(slot), action, ret, stack(slot + m), discount, ent)
    return (ks[0], ks[-1] + 1), out


def assert_sd_batch(batch, ref, slots):
    assert batch.obs.dtype == torch.uint8 and batch.obs.shape == (len(slots), SD_STACK, *SD_FRAME)
    for i, s in enumerate(slots):
        obs, action, ret, next_obs, discount, ent = ref[s]
        np.testing.assert_array_equal(batch.obs[i].numpy(), obs)
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), next_obs)
        assert batch.actions[i].item() == action
        assert batch.returns[i].item() == pytest.approx(ret, rel=1e-5, abs=1e-6)
        assert batch.discounts[i].item() == pytest.approx(discount, rel=1e-6, abs=1e-7)
        assert batch.old_entropy[i].item() == pytest.approx(ent, rel=1e-6)


@pytest.mark.parametrize("size", [100, 23])  # 23 < the 37 slots written: the ring wraps
def test_sdsac_tensor_buffer_draws_the_previous_buffers_batches(size):
    # bugs caught: a stack one slot off or running across its episode's first frame, next obs taken at t + n whatever
    # the episode's end, a termination's discount left at gamma^m, obs and next obs swapped, the slots of the wrong
    # transitions (k % size mixed up), a different RNG use than the previous buffer's torch.randint (the same seed
    # draws other batches), frames reshaped with H and W swapped
    rb, frames, first, transitions = fill_sd(size)
    (lo, hi), ref = sd_reference(frames, first, transitions, size)
    assert (rb.lo, rb.hi) == (lo, hi) and hi - lo > 8
    # cut short by a truncation
    assert any(d[4] == 0 for d in ref.values()) and any(d[4] > GAMMA**SD_NSTEP + 1e-6 for d in ref.values())
    torch.manual_seed(5)
    # what the previous buffer drew: k, then trans_slot[k % size]
    draws = [torch.randint(lo, hi, (n,)) for n in (64, 5)]
    torch.manual_seed(5)
    for k in draws:  # two batches: the RNG goes on as the previous buffer's did
        assert_sd_batch(rb.sample(len(k)), ref, [transitions[i][0] for i in k.tolist()])


# ---- both: the branches a GPU takes, run with "meta" tensors (shapes and devices, no data) ----


@pytest.mark.parametrize("storage,device", [(CPU, META), (META, META)], ids=["host-frames", "device-frames"])
def test_the_other_device_branches_run_and_hand_batches_to_the_training_device(storage, device, monkeypatch):
    # bugs caught: a numpy call on the frames or the gathered batch (a GPU tensor has no .numpy()), a batch part left on
    # the host or on the frames' device instead of the training device, indices left on the host for frames on the
    # device, a batch of the wrong shape or dtype
    index_select = torch.index_select

    def same_device_index_select(input, dim, index, *, out):
        assert index.device == input.device == out.device  # as CUDA's kernel insists; meta's does not check
        return index_select(input, dim, index, out=out)

    monkeypatch.setattr(torch, "index_select", same_device_index_select)
    rb, *_ = fill_drq(17, storage)
    batch = rb.sample(8, device)
    assert [(tuple(x.shape), x.dtype, x.device) for x in batch] == [
        ((8, 3 * STACK, *FRAME[1:]), torch.uint8, device),
        ((8, ACT), torch.float32, device),
        ((8,), torch.float32, device),
        ((8,), torch.float32, device),
        ((8, 3 * STACK, *FRAME[1:]), torch.uint8, device),
    ]
    assert rb.frames.device == storage
    rb, *_ = fill_sd(23, storage, device)
    batch = rb.sample(8)
    stacks = ((8, SD_STACK, *SD_FRAME), torch.uint8, device)
    assert [(tuple(x.shape), x.dtype, x.device) for x in batch] == [
        stacks,
        ((8,), torch.int64, device),
        ((8,), torch.float32, device),
        stacks,
        ((8,), torch.float32, device),
        ((8,), torch.float32, device),
    ]
    assert {t.device for t in (rb.frames, rb.first, rb.rewards, rb.ends, rb.discount_powers)} == {storage}


def test_memory_per_slot_is_one_frame_and_a_few_bytes():
    # bugs caught: the frames stored wider than uint8, a stack or next-obs copy kept per slot, per-slot metadata
    # on the device grown into a second frame
    rb = drq.FrameReplayBuffer(1000, (3, 84, 84), 6, 3, 3, 0.99, 0)
    assert rb.nbytes / rb.capacity == 3 * 84 * 84 + 4 * 6 + 4 + 4 + 8  # about 21.2 kB
    rb = sd.ReplayBuffer(1000, (84, 84), 3, 0.99, CPU)
    assert 84 * 84 < rb.nbytes / rb.size <= 84 * 84 + 48  # about 7.1 kB


@pytest.mark.parametrize("module", ["drqv2", "sdsac"])
def test_a_saved_and_loaded_buffer_draws_the_same_batches(module):
    # bugs caught: a buffer array left out of the state dict or not loaded back (the frames, SD-SAC's host copy of
    # the transitions' slots), the whole ring saved instead of the written part, counters not restored
    if module == "drqv2":
        rb, *_ = fill_drq(17)
        fresh = drq.FrameReplayBuffer(17, FRAME, ACT, STACK, NSTEP, GAMMA, 99)
    else:
        rb, *_ = fill_sd(100)
        fresh = sd.ReplayBuffer(100, SD_FRAME, SD_NSTEP, GAMMA, CPU)
    state = rb.state_dict()
    if module == "sdsac":
        assert all(len(v) == rb.written for v in state.values() if isinstance(v, torch.Tensor))  # 37 of 100 slots
    f = io.BytesIO()
    torch.save(state, f)
    f.seek(0)
    fresh.load_state_dict(torch.load(f))
    if module == "drqv2":
        fresh.rng.bit_generator.state = rb.rng.bit_generator.state
    torch.manual_seed(7)
    a = rb.sample(32, CPU) if module == "drqv2" else rb.sample(32)
    torch.manual_seed(7)
    b = fresh.sample(32, CPU) if module == "drqv2" else fresh.sample(32)
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x, y)


# ---- main builds its buffer where buffer_device says ----


class Built(Exception):
    """Raised by a stand-in buffer once main has built it."""


@pytest.mark.parametrize("module", ["drqv2", "sdsac"])
def test_main_puts_the_buffer_where_buffer_device_says(module, monkeypatch, tmp_path):
    # bug caught: main building the buffer in host memory (or on the training device) whatever buffer_device says,
    # or asking it about the wrong number of bytes
    monkeypatch.chdir(tmp_path)
    asked, built = [], []
    m = drq if module == "drqv2" else sd

    def placement(nbytes, device):
        asked.append((nbytes, device))
        return META

    monkeypatch.setattr(m, "buffer_device", placement)
    monkeypatch.setattr(m, "check_args", lambda args: None)
    if module == "drqv2":

        class Env:
            obs_shape, act_dim = (9, 16, 16), 2

            def __init__(self, *args):
                pass

        class Buffer:
            def __init__(self, *args):
                built.append(args[-1])
                raise Built

        monkeypatch.setattr(drq, "PixelEnv", Env)
        monkeypatch.setattr(drq, "FrameReplayBuffer", Buffer)
        args = drq.Args(buffer_size=1000, actor_hidden=(8,), critic_hidden=(8,), feature_dim=8)
        frame_bytes = 3 * 16 * 16
    else:

        class Space:
            shape, n = (4, 36, 36), 3

        class Env:
            observation_space, action_space = Space, Space

            def reset(self, seed=None):
                pass

        class Buffer:
            def __init__(self, *args):
                built.append(args[-1])
                raise Built

        monkeypatch.setattr(sd, "make_env", lambda *args: Env())
        monkeypatch.setattr(sd, "ReplayBuffer", Buffer)
        args = sd.Args(buffer_size=1000, actor_hidden=(8,), critic_hidden=(8,))
        frame_bytes = 36 * 36
    with pytest.raises(Built):
        m.main(args)
    assert asked == [(1000 * frame_bytes, CPU)] and built == [META]
