"""No flag silently ignored (issue 25): every field of each script's Args, set away from its value in a tiny run,
changes what the run leaves behind (tiny_runs.py's fingerprint: its logged scalars, the state dicts of what a
checkpoint holds, optimizer hyperparameters included, the files it writes, its console, what main handed to the
environments, Weights and Biases and torch.compile), or is listed below with the reason it cannot here. A flag
added to Args and never read fails this test until it does something or is listed."""

from dataclasses import fields
from typing import Literal, get_args, get_origin

import pytest
import torch
from tiny_runs import MODULES, TINY, differences, run, tiny_args

CUDA = torch.cuda.is_available()
# every run here: Weights and Biases on (a stand-in) and Critic-I in T, so that their flags act on a tiny run
BASE = {"track": True, "critic_modes": "TTT"}
BRN = {"actor_norm": "brn", "critic_norm": "brn", "brn_warmup_steps": 0}  # renormalizing from the first update
# flags that need others to act on a tiny run (set in both runs compared)
COMPANIONS = {
    "checkpoint_buffer": {"checkpoint_freq": 1000},  # one checkpoint, at the end
    "cudagraphs": {"compile": True},
    "brn_warmup_steps": BRN,
    "brn_rmax": BRN,
    "brn_dmax": BRN,
    ("sac_mabn.py", "alpha"): {"autotune": False},
    ("ddpg_mabn.py", "target_noise_clip"): {"target_policy_noise": 0.5},
    ("sdsac_mabn.py", "alpha_lr"): {"autotune": True},
    ("sdsac_mabn.py", "target_entropy_ratio"): {"autotune": True},
}
# values where the rule of alternative() would give one without an effect here, or none
ALTERNATIVES = {
    "brn_rmax": 1.0,  # r clipped to 1
    "brn_dmax": 0.0,  # d clipped to 0
    "eval_freq": 2,  # the tiny runs evaluate at the end only
    "checkpoint_freq": 1000,  # they write none: now one, at the end
    "log_freq": 1000,  # they log every update: now only the first or last
    ("drqv2_mabn.py", "n_step"): 2,  # 3 agent steps of warm-up hold no longer window
    ("sdsac_mabn.py", "n_step"): 2,
    ("drqv2_mabn.py", "action_repeat"): 1,
    ("sdsac_mabn.py", "q_clip_c"): 1e-9,  # the online critics are still within 0.25 of the target ones
    ("ddpg_mabn.py", "env_id"): "FlagTiny2-v0",
    ("sac_mabn.py", "env_id"): "FlagTiny2-v0",
    ("crossq_mabn.py", "env_id"): "FlagTiny2-v0",
    ("drqv2_mabn.py", "env_id"): "walker_walk",
    ("sdsac_mabn.py", "env_id"): "ALE/Breakout-v5",
    ("drqv2_mabn.py", "stddev_schedule"): "0.5",
}
# flags with no effect that this machine can show, and why
INERT = {} if CUDA else {"cuda": "no CUDA device here: the run is on the CPU either way, as its startup line says"}
REFUSED_HERE = {} if CUDA else {"cudagraphs": "CUDA graphs need a CUDA device (gpu_checks/ runs them)"}


def companions(script: str, name: str) -> dict:
    return BASE | COMPANIONS.get((script, name), COMPANIONS.get(name, {}))


def alternative(script: str, name: str):
    """The value a flag is set to: ALTERNATIVES' where given, else one of the field's type away from the tiny run's
    value (--resume: test_every_flag... resumes a checkpoint of the same tiny run)."""
    if (script, name) in ALTERNATIVES or name in ALTERNATIVES:
        return ALTERNATIVES.get((script, name), ALTERNATIVES.get(name))
    kind = {f.name: f.type for f in fields(MODULES[script].Args)}[name]
    value = getattr(tiny_args(script, **companions(script, name)), name)
    if kind is bool:
        return not value
    if get_origin(kind) is Literal:
        return next(v for v in get_args(kind) if v != value)
    if kind is int:
        return value + 1
    if kind is float or kind == float | None:
        return value / 2 if value else 0.5
    if kind is str:
        return value + "-x"
    if kind == str | None:
        return "someone"
    if get_origin(kind) is tuple and get_args(kind)[1:] == (...,):
        return tuple(v + 1 for v in value)
    if kind == tuple[float, float]:
        return (value[0] + 1, value[1] - 0.5)
    raise AssertionError(f"no alternative value for --{name} of type {kind}: give one in ALTERNATIVES")


@pytest.mark.parametrize("script", list(TINY))
def test_every_flag_changes_a_tiny_run_or_says_why_it_cannot(script, monkeypatch, tmp_path, capsys):
    # bugs caught: a flag that main never hands on, such as issue 25's --adam-beta1 that never reached Adam, or the
    # next flag added to Args and never read; a flag listed as inert here that does act
    references, problems = {}, []
    for name in (f.name for f in fields(MODULES[script].Args)):
        extra = companions(script, name)
        key = tuple(sorted(extra.items()))
        if key not in references and name not in REFUSED_HERE:
            references[key] = run(script, monkeypatch, tmp_path / f"reference-{len(references)}", capsys, **extra)
            assert "refused" not in references[key], references[key]
            if len(references) == 1:  # the fingerprint of one configuration is the same in every run
                again = run(script, monkeypatch, tmp_path / "reference-again", capsys, **extra)
                assert differences(references[key], again) == [], "two runs of one configuration differ"
        if name == "resume":
            value = first_run_dir(script, monkeypatch, tmp_path / "resumed", capsys, **extra)
        else:
            value = alternative(script, name)
        changed = run(
            script, monkeypatch, tmp_path / name, capsys, reference=references.get(key), **extra | {name: value}
        )
        flag = f"--{name.replace('_', '-')} {value!r}"
        if name in REFUSED_HERE:
            if flag.split()[0] not in changed.get("refused", ""):
                problems.append(f"{flag} was not refused here ({REFUSED_HERE[name]}): {changed}")
        elif name in INERT:
            if differences(references[key], changed):
                problems.append(
                    f"{flag} is listed as inert ({INERT[name]}) but changed {differences(references[key], changed)}"
                )
        elif "refused" in changed:
            problems.append(f"{flag} was refused: {changed['refused']}")
        elif not differences(references[key], changed):
            problems.append(f"{flag} changed nothing")
    assert not problems, f"{script}:\n" + "\n".join(problems)


def first_run_dir(script: str, monkeypatch, tmp_path, capsys, **flags) -> str:
    """The run directory of a tiny run that wrote a checkpoint, for --resume."""
    run(script, monkeypatch, tmp_path, capsys, **flags | {"checkpoint_freq": 1000})
    (run_dir,) = (tmp_path / "runs").iterdir()
    return str(run_dir)


# (script, flags whose last one another turns off, the flags that turn it on)
WANDB = [(s, {"wandb_entity": "someone"}, {"track": True}) for s in TINY] + [
    ("sac_mabn.py", {"wandb_project_name": "p"}, {"track": True})
]
REFUSALS = WANDB + [
    ("ddpg_mabn.py", {"target_noise_clip": 0.2}, {"target_policy_noise": 0.1}),
    ("sac_mabn.py", {"alpha": 0.05}, {"autotune": False}),
    ("sac_mabn.py", {"optimizer": "sgd", "adam_beta1": 0.5}, {"optimizer": "adam"}),
    ("crossq_mabn.py", {"optimizer": "sgd", "adam_beta1": 0.9}, {"optimizer": "adam"}),
    ("sac_mabn.py", {"crossq_style": True, "tau": 0.01}, {"crossq_style": False}),
    ("sac_mabn.py", {"crossq_style": True, "target_network_frequency": 2}, {"crossq_style": False}),
    ("sac_mabn.py", {"crossq_style": True, "target_norm_stats": "copy"}, {"crossq_style": False}),
    ("sdsac_mabn.py", {"alpha_lr": 1e-3}, {"autotune": True}),
    ("sdsac_mabn.py", {"target_entropy_ratio": 0.7}, {"autotune": True}),
    ("sdsac_mabn.py", {"q_clip": False, "q_clip_c": 0.1}, {"q_clip": True}),
    ("sdsac_mabn.py", {"entropy_penalty": False, "entropy_penalty_beta": 0.1}, {"entropy_penalty": True}),
]


@pytest.mark.parametrize("script, flags, enabling", REFUSALS)
def test_a_flag_that_another_flag_turns_off_is_refused_in_one_sentence(script, flags, enabling, monkeypatch):
    # bugs caught: --alpha given under --autotune (which starts from 1 and ignores it), --adam-beta1 under --optimizer
    # sgd, --target-noise-clip without target noise, SD-SAC's --alpha-lr without --autotune, ... silently dropped;
    # the refusal applied to a run being resumed, which was started before it and could then never go on
    m = MODULES[script]
    monkeypatch.setattr(m, "check_rendering", lambda: None, raising=False)  # drqv2: an EGL context (test_drqv2.py)
    name = f"--{list(flags)[-1].replace('_', '-')}"
    with pytest.raises(m.ConfigError) as refused:
        m.check_args(tiny_args(script, **flags))
    message = str(refused.value)
    assert name in message and message.endswith(".") and message.count(". ") == 0, message
    m.check_args(tiny_args(script, **flags | enabling))  # where it acts, it is accepted
    m.check_args(tiny_args(script, **flags, resume="runs/earlier"))  # and a run that has it still resumes


IDLE_NORM_FLAGS = {"bn_momentum": 0.5, "bn_eps": 0.5, "brn_warmup_steps": 5, "brn_rmax": 2.0, "brn_dmax": 1.0}
IDLE_NORM_FLAGS |= {
    "norm_position": "before-linear",
    "actor_modes": "TE",
    "critic_modes": "TTE",
    "target_norm_stats": "copy",
}


@pytest.mark.parametrize("script", list(TINY))
def test_norm_flags_without_their_layers_are_named_on_the_startup_line_and_change_nothing(
    script, monkeypatch, tmp_path, capsys
):
    # bugs caught: a norm flag given to a network without that norm (as a study sweeping the norms gives every cell
    # the same flags) dropped without a word, or named as idle where it acts (then the run changes); the startup line
    # naming flags left at their defaults
    m = MODULES[script]
    defaults = m.Args()
    idle = {
        k: v if v != getattr(defaults, k) else alternative(script, k)
        for k, v in IDLE_NORM_FLAGS.items()
        if hasattr(defaults, k)
    }
    origin = {"actor_norm": "none", "critic_norm": "none"} | (
        {"encoder_norm": "bn"} if script == "drqv2_mabn.py" else {}
    )
    built, built_idle = {}, {}
    reference = run(script, monkeypatch, tmp_path / "reference", capsys, built, **origin)
    changed = run(script, monkeypatch, tmp_path / "changed", capsys, built_idle, **origin | idle)
    # every number the same, but for float rounding (CrossQ's Critic-II and Critic-III: one joint pass or two), in the
    # logs and in the state dicts (whose layers --norm-position before-linear numbers otherwise, Identity among them)
    assert set(differences(reference, changed)) <= {"console", "scalars", "summary", "objects", "setup"}
    for key, value in reference["summary"].items():
        assert changed["summary"][key] == (pytest.approx(value, rel=1e-5) if isinstance(value, float) else value), key
    assert [s[:2] for s in changed["scalars"]] == [s[:2] for s in reference["scalars"]]
    assert [s[2] for s in changed["scalars"]] == pytest.approx([s[2] for s in reference["scalars"]], rel=1e-5)
    assert set(built_idle) == set(built)
    for name in set(built) - {"run"}:
        (plain, numbers), (plain_idle, numbers_idle) = leaves(built[name]), leaves(built_idle[name])
        assert plain_idle == plain, name
        torch.testing.assert_close(numbers_idle, numbers, rtol=1e-5, atol=1e-7)
    (line,) = [line for line in changed["console"] if line.startswith("run ")]
    named = line.split("; these flags do nothing here: ")[1].split(", ")
    assert sorted(n.split(" (")[0] for n in named) == sorted(named_flags(idle))
    assert "these flags" not in reference["console"][0]
    # no other flag is named, whatever its value
    every = {f.name: alternative(script, f.name) for f in fields(m.Args) if f.name != "resume"} | origin
    assert {n.split(" (")[0] for n in m.inert_flags(tiny_args(script, **every))} <= set(named_flags(idle))
    # where the networks have the layers, none is named; with BN in the critics only, the actor's modes are
    assert m.inert_flags(tiny_args(script, **idle | {"actor_norm": "brn", "critic_norm": "brn"})) == []
    partly = m.inert_flags(tiny_args(script, **idle | {"actor_norm": "none", "critic_norm": "bn"}))
    assert [n.split(" (")[0] for n in partly] == ["--brn-warmup-steps", "--brn-rmax", "--brn-dmax", "--actor-modes"]


def named_flags(names) -> list[str]:
    return [f"--{name.replace('_', '-')}" for name in names]


def leaves(obj) -> tuple[list, torch.Tensor]:
    """What a checkpoint saves of `obj`, names left out: its plain values and its numbers, in their order."""
    plain, numbers = [], []

    def walk(v):
        if isinstance(v, torch.Tensor):
            numbers.append(v.detach().double().reshape(-1))
        elif isinstance(v, dict):
            for item in v.values():
                walk(item)
        elif isinstance(v, (list, tuple)):
            for item in v:
                walk(item)
        else:
            plain.append(v)

    walk(obj if isinstance(obj, torch.Tensor) else obj.state_dict())
    return plain, torch.cat(numbers) if numbers else torch.zeros(0)
