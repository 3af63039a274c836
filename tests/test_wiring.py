"""What main hands on, in every script that has it, checked on tiny runs of the real main (tiny_runs.py): the
optimizers it builds (each one's parameters, learning rate and Adam betas), buffer_x reaching Critic-I, the
temperature of the soft Q-bias estimate, and a NaN evaluation return ending the run as diverged (exit status 3).
The update functions' own tests pass these values in by hand, so they cannot see main drop one (issue 25)."""

import inspect
import json
import math

import pytest
import torch
from tiny_runs import MODULES, TINY, run, run_as_main

# per optimizer main builds: the objects whose parameters it trains, the flag of its learning rate and its Adam beta1
# (a flag, or the fixed value the flag's help names; None: not Adam)
OPTIMIZERS = {
    "ddpg_mabn.py": {
        "actor_optimizer": (("actor",), "learning_rate", 0.9),
        "q_optimizer": (("qf",), "learning_rate", 0.9),
    },
    "sac_mabn.py": {
        "actor_optimizer": (("actor",), "policy_lr", "adam_beta1"),
        "q_optimizer": (("qf",), "q_lr", "adam_beta1"),
        "alpha_optimizer": (("log_alpha",), "q_lr", 0.9),  # "the temperature's Adam keeps 0.9"
    },
    "crossq_mabn.py": {
        "actor_optimizer": (("actor",), "policy_lr", "adam_beta1"),
        "q_optimizer": (("qf",), "q_lr", "adam_beta1"),
        "alpha_optimizer": (("log_alpha",), "policy_lr", 0.9),  # CrossQ: the temperature learns at the actor's rate
    },
    "drqv2_mabn.py": {
        "encoder_optimizer": (("encoder",), "q_lr", 0.9),  # the critic loss trains the encoder
        "actor_optimizer": (("actor",), "policy_lr", 0.9),
        "critic_optimizer": (("critic",), "q_lr", 0.9),
    },
    "sdsac_mabn.py": {
        "actor_optimizer": (("actor",), "policy_lr", 0.9),
        "q_optimizer": (("encoder", "qf"), "q_lr", 0.9),  # the critic loss trains the shared encoder
        "alpha_optimizer": (("log_alpha",), "alpha_lr", 0.9),
    },
}
LRS = {"learning_rate": 2e-3, "policy_lr": 3e-3, "q_lr": 5e-3, "alpha_lr": 7e-3}


def parameters(obj) -> set[int]:
    return {id(obj)} if isinstance(obj, torch.Tensor) else {id(p) for p in obj.parameters()}


@pytest.mark.parametrize("script", list(OPTIMIZERS))
def test_each_optimizer_main_builds_gets_its_parameters_learning_rate_and_betas(script, monkeypatch, tmp_path, capsys):
    # bugs caught: make_optimizer's Adam built with betas (0.9, 0.999), so --adam-beta1 (0.5 in the paper's SAC and in
    # CrossQ) never reaches it (issue 25's first break, which every other test passed); --adam-beta1 given to the
    # temperature's Adam too; --policy-lr and --q-lr swapped, or the temperature's rate from the wrong flag; an
    # optimizer over the wrong network, or without the encoder that the critic loss trains
    args = MODULES[script].Args()
    flags = {k: v for k, v in LRS.items() if hasattr(args, k)} | (
        {"adam_beta1": 0.5} if hasattr(args, "adam_beta1") else {}
    )
    flags |= {"autotune": True} if hasattr(args, "autotune") else {}
    built = {}
    assert run(script, monkeypatch, tmp_path, capsys, built, **flags)["summary"]["status"] == "completed"
    optimizers = {name: obj for name, obj in built.items() if isinstance(obj, torch.optim.Optimizer)}
    assert set(optimizers) == set(OPTIMIZERS[script])
    for name, (owners, lr_flag, beta1) in OPTIMIZERS[script].items():
        (group,) = optimizers[name].param_groups
        assert {id(p) for p in group["params"]} == set().union(*(parameters(built[o]) for o in owners)), name
        assert group["lr"] == flags[lr_flag], name
        assert isinstance(optimizers[name], torch.optim.Adam)
        assert group["betas"] == (flags.get(beta1, beta1), 0.999), name


# the script's replay buffer class and where update_actor takes buffer_x
BUFFERS = {"drqv2_mabn.py": ("FrameReplayBuffer", 2)}


@pytest.mark.parametrize("script", list(TINY))
def test_buffer_x_main_samples_reaches_critic_i(script, monkeypatch, tmp_path, capsys):
    # bug caught: main sampling the buffer_x rows and handing update_actor None (or the update's own batch) instead:
    # Critic-I's batch statistics then come from the policy's actions only and the paper's buffer_x is off without a
    # word (issue 25's second break; the update function's own test passes the rows itself)
    m = MODULES[script]
    buffer_class, position = BUFFERS.get(script, ("ReplayBuffer", 1))
    samples, handed = [], []
    real_sample, real_steps = getattr(m, buffer_class).sample, m.update_steps

    def sample(self, n, *args):
        samples.append(real_sample(self, n, *args))
        return samples[-1]

    def update_steps(*args, **kwargs):
        update_critic, update_actor = real_steps(*args, **kwargs)

        def actor_step(*step_args):
            handed.append(step_args[position])
            return update_actor(*step_args)

        return update_critic, actor_step

    monkeypatch.setattr(getattr(m, buffer_class), "sample", sample)
    monkeypatch.setattr(m, "update_steps", update_steps)
    built = {}
    fingerprint = run(
        script, monkeypatch, tmp_path, capsys, built, batch_size=4, critic_modes="TTT", critic_i_mix_ratio=2
    )
    assert fingerprint["summary"]["status"] == "completed" and handed
    for buffer_x in handed:  # each actor update got rows that main sampled from the buffer for it, batch_size // 2
        assert buffer_x is not None and any(buffer_x is s for s in samples) and len(buffer_x.obs) == 2
    critic = built["critic" if "critic" in built else "qf"]
    assert len(critic.critic_i_batch) == 4 + 2  # the last Critic-I pass normalized policy rows and buffer_x rows


@pytest.mark.parametrize("script", ["sac_mabn.py", "crossq_mabn.py", "sdsac_mabn.py"])
def test_the_soft_q_bias_estimate_gets_the_temperature_the_run_has_now(script, monkeypatch, tmp_path, capsys):
    # bug caught: evaluation() handing estimate_soft_q_bias --alpha (the flag) instead of the current temperature:
    # under --autotune the entropy bonus of every Monte-Carlo return is then wrong (issue 25's third break; the
    # estimate's own tests pass the temperature in by hand)
    m = MODULES[script]
    real, built, seen = m.estimate_soft_q_bias, {}, []

    def estimate(*args, **kwargs):
        seen.append((inspect.signature(real).bind(*args, **kwargs).arguments["alpha"], built["alpha"].item()))
        return real(*args, **kwargs)

    monkeypatch.setattr(m, "estimate_soft_q_bias", estimate)
    # two evaluations, the temperature moving
    flags = dict(autotune=True, eval_freq=TINY[script]["total_timesteps"] - 1)
    assert run(script, monkeypatch, tmp_path, capsys, built, **flags)["summary"]["status"] == "completed"
    assert len(seen) == 2
    for handed, current in seen:
        assert handed == current
    assert seen[-1][1] != m.Args().alpha  # the temperature has moved away from --alpha, so the two can be told apart


def nan_evaluations(namespace: dict) -> None:
    real = namespace["evaluate"]
    namespace["evaluate"] = lambda *args, **kwargs: real(*args, **kwargs) | {"eval/episodic_return": math.nan}


@pytest.mark.parametrize("script", list(TINY))
def test_a_nan_evaluation_return_ends_the_run_as_diverged_with_exit_status_3(script, monkeypatch, tmp_path, capsys):
    # bugs caught: log_evaluation testing math.isinf instead of not math.isfinite: the run trains on, records NaN as
    # its final return and exits 0 as completed (issue 25's fourth break; divergence was tested for losses only); the
    # __main__ block's status -> exit status map
    steps = TINY[script]["total_timesteps"]
    status = run_as_main(script, monkeypatch, tmp_path, nan_evaluations, total_timesteps=2 * steps, eval_freq=steps)
    (run_dir,) = (tmp_path / "runs").iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert status == 3 and summary["status"] == "diverged"
    assert summary["steps"] == steps and summary["final_eval_return"] is None  # it stopped at the evaluation
    assert f"diverged at step {steps}: the evaluation return is not finite" in capsys.readouterr().err
