"""What main and the update steps owe the run block and the checkpoints, checked on a tiny run of each script's real
main: the count of updates, the latest losses that a checkpoint saves, and the temperature tensor that it saves.
(Critic-I's batch, which actor_gradients leaves on the critic for the Q bias, is checked in every script by
test_wiring.py's buffer_x test.)"""

import pytest
import tiny_runs
import torch

SCRIPTS = list(tiny_runs.TINY)
FLAGS = {"sdsac_mabn.py": {"autotune": True}}  # SD-SAC's temperature is fixed by default


def counted_updates(m, monkeypatch) -> dict:
    """Wrap the script's update steps so that calls of update_critic are counted."""
    calls = {"critic": 0}
    real = m.update_steps

    def update_steps(*args, **kwargs):
        update_critic, update_actor = real(*args, **kwargs)

        def critic(*a, **kw):
            calls["critic"] += 1
            return update_critic(*a, **kw)

        return critic, update_actor

    monkeypatch.setattr(m, "update_steps", update_steps)
    return calls


@pytest.mark.parametrize("script", SCRIPTS)
def test_main_counts_its_updates_keeps_its_latest_losses_in_the_run_and_refreshes_alpha_in_place(
    script, monkeypatch, tmp_path, capsys
):
    # bugs caught: main's loop without run.count_update() (summary.json's updates and update SPS then 0), main
    # keeping the losses in a dict of its own (`metrics = {}` and `metrics |= update_critic(data)`: a checkpoint then
    # saves no loss, and a resumed run logs none until each is computed again), update_actor no longer refreshing the
    # alpha tensor in place (`temperature.alpha.copy_(...)` dropped: checkpoints and the critic's target then hold
    # the first alpha)
    calls = counted_updates(tiny_runs.MODULES[script], monkeypatch)
    built = {}
    fingerprint = tiny_runs.run(script, monkeypatch, tmp_path, capsys, built=built, **FLAGS.get(script, {}))
    assert calls["critic"] > 1 and fingerprint["summary"]["updates"] == calls["critic"]
    last = {tag: value for tag, _, value in fingerprint["scalars"]}  # the last logged value of each tag
    metrics = built["run"].metrics  # what a checkpoint saves as the latest losses
    assert {"losses/qf_loss", "losses/actor_loss"} <= set(metrics)
    assert all(float(v) == pytest.approx(last[k], rel=1e-6) for k, v in metrics.items()), (metrics, last)
    if "log_alpha" in built:
        assert built["log_alpha"].item() != 0.0  # the temperature was trained
        torch.testing.assert_close(built["alpha"], built["log_alpha"].detach().exp())
