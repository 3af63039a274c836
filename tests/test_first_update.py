"""The line every script prints at its first update (PassTrace, show_first_update): each pass in the order it ran,
the mode its batch-norm layers ran in, and whose running statistics moved, checked against the mode strings the
flags ask for and against hooks of this test's own on the same layers."""

import re

import pytest
import tiny_runs
import torch
from torch import nn

# per script, flags of a tiny run and mode strings its line must hold
CASES = [
    ("ddpg_mabn.py", {}, ["Actor-II T (actor_target)", "Critic-III T (qf_target)", "Critic-II T (qf)", "Actor-I T (actor)", "Critic-I E (qf)"]),
    ("ddpg_mabn.py", {"actor_modes": "ET", "critic_modes": "TEE"}, ["Actor-I E (actor)", "Critic-I T (qf)", "Critic-III E (qf_target)"]),
    ("sac_mabn.py", {}, ["Actor-II T (actor)", "Critic-III T (qf_target)", "Critic-II T (qf)", "Actor-I T (actor)", "Critic-I E (qf)"]),
    ("sac_mabn.py", {"crossq_style": True, "actor_modes": "TE", "critic_modes": "TTT"}, ["Actor-II E (actor)", "Critic-II+III T (qf)", "Critic-I T (qf)"]),
    ("crossq_mabn.py", {}, ["Actor-II T (actor)", "Critic-II+III T (qf)", "Actor-I T (actor)", "Critic-I E (qf)"]),
    ("crossq_mabn.py", {"critic_modes": "ETE"}, ["Critic-III E (qf)", "Critic-II T (qf)"]),
    ("drqv2_mabn.py", {"critic_modes": "TET"}, ["Actor-II T (actor)", "Critic-III T (critic_target)", "Critic-II E (critic)", "Critic-I T (critic)"]),
    ("sdsac_mabn.py", {}, ["Actor-II T (actor)", "Critic-III T (qf_target)", "Critic-III (Q-clip anchor) T (qf_target)", "Critic-I E (qf)"]),
]  # fmt: skip


def hook_count(m, monkeypatch) -> dict:
    """Wrap the script's update steps so that their first calls are watched by hooks of this test: the passes as
    (mode, network) in the order the layers ran, a pass starting at its network's first batch norm (or another
    network), and the networks whose float buffers changed."""
    seen = {"passes": [], "moved": set()}
    real = m.update_steps

    def update_steps(nets, *args, **kwargs):
        named = {k: v for k, v in nets._asdict().items() if isinstance(v, nn.Module)}
        first = {"critic", "actor"}

        def watched(which, update):
            def call(*a, **kw):
                if which not in first:
                    return update(*a, **kw)
                first.discard(which)
                calls, hooks = [], []
                for name, net in named.items():
                    bns = [x for x in net.modules() if isinstance(x, nn.modules.batchnorm._BatchNorm)]
                    for i, bn in enumerate(bns):
                        hooks.append(
                            bn.register_forward_hook(
                                lambda mod, inp, out, name=name, i=i: calls.append((name, i, mod.training))
                            )
                        )
                before = {
                    name: [b.clone() for b in net.buffers() if b.is_floating_point()] for name, net in named.items()
                }
                result = update(*a, **kw)
                for h in hooks:
                    h.remove()
                for name, net in named.items():
                    after = [b for b in net.buffers() if b.is_floating_point()]
                    seen["moved"] |= (
                        {name}
                        if any(not torch.equal(x, y) for x, y in zip(before[name], after, strict=True))
                        else set()
                    )
                for name, i, training in calls:
                    if i == 0 or not seen["passes"] or seen["passes"][-1][1] != name:
                        seen["passes"].append(["", name])
                    seen["passes"][-1][0] += "T" if training else "E"
                return result

            return call

        update_critic, update_actor = real(nets, *args, **kwargs)
        return watched("critic", update_critic), watched("actor", update_actor)

    monkeypatch.setattr(m, "update_steps", update_steps)
    return seen


@pytest.mark.parametrize("script,flags,expected", CASES, ids=[f"{c[0][:-8]}-{i}" for i, c in enumerate(CASES)])
def test_first_update_line_shows_the_modes_the_layers_ran_in(script, flags, expected, monkeypatch, tmp_path, capsys):
    # bug caught: PassTrace's hook reading `not layer.training` (E printed for a T pass), or a step's
    # set_mode naming another step (set_mode(qf, args.critic_modes[0], "Critic-II") in actor_gradients), or
    # __exit__ not adding a network whose buffers moved
    seen = hook_count(tiny_runs.MODULES[script], monkeypatch)
    fingerprint = tiny_runs.run(script, monkeypatch, tmp_path, capsys, **flags)
    lines = [line for line in fingerprint["console"] if line.startswith("first update: ")]
    assert len(lines) == 1, fingerprint["console"]
    for text in expected:
        assert f" {text}," in lines[0] or f" {text};" in lines[0], (text, lines[0])
    passes, moved = lines[0][len("first update: ") :].split("; running stats moved: ")
    shown = re.findall(r" (\S+) \((\w+)\)(?:,|$)", " " + passes)
    assert [(mode, net) for mode, net in shown] == [
        (m[0] if len(set(m)) == 1 else f"mixed {m}", n) for m, n in seen["passes"]
    ]
    assert set(moved.split(", ")) - {"none"} == seen["moved"]
