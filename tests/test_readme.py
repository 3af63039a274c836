"""README.md's "MA-BN in your own code" snippet, extracted and run, so that it cannot rot."""

import re

import torch
from conftest import ROOT


def readme_section() -> str:
    readme = (ROOT / "README.md").read_text()
    return readme[readme.index("## MA-BN in your own code") :]


def readme_snippet() -> str:
    return re.search(r"```python\n(.*?)```", readme_section(), re.S).group(1)


def readme_output() -> str:
    """The lines the README says the snippet prints."""
    return re.search(r"```text\n(.*?)```", readme_section(), re.S).group(1)


def run_snippet() -> dict:
    namespace = {"__name__": "readme_snippet"}
    exec(compile(readme_snippet(), "README.md:MA-BN in your own code", "exec"), namespace)
    return namespace


NETS = ("actor", "critic", "actor_target", "critic_target")


def spy(ns: dict) -> list[tuple[str, bool]]:
    """(network, BN in train mode?) for every BatchNorm1d forward from now on."""
    seen = []
    for name in NETS:
        for module in ns[name].modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.register_forward_pre_hook(lambda m, _, name=name: seen.append((name, m.training)))
    return seen


def running_stats(ns: dict) -> dict[str, list[torch.Tensor]]:
    return {name: [b.clone() for b in ns[name].buffers() if b.is_floating_point()] for name in NETS}


def moved(before: dict, after: dict) -> set[str]:
    return {name for name in NETS if not all(torch.equal(x, y) for x, y in zip(before[name], after[name], strict=True))}


def batch(n: int = 16) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(0)
    return (
        torch.randn(n, 3, generator=g),
        torch.rand(n, 1, generator=g) * 2 - 1,
        torch.randn(n, 1, generator=g),
        torch.randn(n, 3, generator=g),
    )


def test_readme_snippet_runs_each_step_in_its_mode_and_moves_only_t_statistics():
    # bug caught: a step's set_mode reading the wrong letter (e.g. critic_modes[1] for Critic-III), or a
    # step without its set_mode (Critic-I left in Critic-II's T): the BN hooks see the wrong mode
    ns = run_snippet()
    assert not ns["actor"].training and ns["action"].shape == (1, 1)  # the snippet ended by acting in E
    seen = spy(ns)
    s, a, r, s2 = batch()
    # MA-BN (TT, ETT), then TET / ET: every letter differs from its neighbours' in one of the two runs
    for actor_modes, critic_modes in (("TT", "ETT"), ("ET", "TET")):
        ns["actor_modes"], ns["critic_modes"] = actor_modes, critic_modes
        seen.clear()
        before = running_stats(ns)
        ns["update_critic"](s, a, r, s2, torch.zeros(len(s), 1))
        expected = [
            ("actor_target", actor_modes[1] == "T"),
            ("critic_target", critic_modes[2] == "T"),
            ("critic", critic_modes[1] == "T"),
        ]
        assert seen == expected, (actor_modes, critic_modes)
        assert moved(before, running_stats(ns)) == {name for name, train in expected if train}
        seen.clear()
        before = running_stats(ns)
        critic_params = [p.clone() for p in ns["critic"].parameters()]
        ns["update_actor"](s)
        expected = [("actor", actor_modes[0] == "T"), ("critic", critic_modes[0] == "T")]
        assert seen == expected, (actor_modes, critic_modes)
        assert moved(before, running_stats(ns)) == {name for name, train in expected if train}
        assert all(torch.equal(p, q) for p, q in zip(critic_params, ns["critic"].parameters(), strict=True))


def test_readme_snippet_target_update_averages_parameters_and_running_statistics():
    # bug caught: the target update over .parameters() only (the running statistics stay frozen: BN-0)
    ns = run_snippet()
    ns["update_critic"](*batch(), torch.zeros(16, 1))  # the online statistics move away from the targets'
    tau, expected, old = ns["tau"], {}, {}
    for name in ("actor", "critic"):
        online, target = ns[name].state_dict(), ns[f"{name}_target"].state_dict()
        old[name] = {k: v.clone() for k, v in target.items()}
        expected[name] = {
            k: old[name][k].lerp(v, tau) if v.is_floating_point() else old[name][k] for k, v in online.items()
        }
        assert any(not torch.equal(v, target[k]) for k, v in online.items() if "running" in k)
    ns["update_targets"]()
    for name in ("actor", "critic"):
        for k, v in ns[f"{name}_target"].state_dict().items():
            torch.testing.assert_close(v, expected[name][k], rtol=0, atol=1e-7, msg=f"{name}_target {k}")


def printed(out: str) -> list[tuple[str, list[tuple[str, str, str]], set[str]]]:
    """show()'s lines as (update, [(step, mode, network)], the networks whose running statistics moved)."""
    lines = []
    for line in out.splitlines():
        update, seen, moved_nets = re.fullmatch(r"(\w+) +(.*); running stats moved: (.*)", line).groups()
        lines.append((update, re.findall(r"([\w-]+) ([TE]) \((\w+)\)", seen), set(moved_nets.split(", ")) - {"none"}))
    return lines


def test_readme_snippet_prints_the_modes_and_moved_statistics_as_they_were(capsys):
    # bugs caught: the snippet's hook binding `name` late (every forward printed as critic_target's), `before` holding
    # the running buffers rather than a copy (every update printed as moving nothing), a step label on another step's
    # forward, the README's printed lines out of date with what the block prints
    ns = run_snippet()
    out = capsys.readouterr().out
    assert out == readme_output()
    assert printed(out) == [
        (
            "update_critic",
            [("Actor-II", "T", "actor_target"), ("Critic-III", "T", "critic_target"), ("Critic-II", "T", "critic")],
            {"critic", "actor_target", "critic_target"},
        ),
        ("update_actor", [("Actor-I", "T", "actor"), ("Critic-I", "E", "critic")], {"actor"}),
        ("update_targets", [], {"actor_target", "critic_target"}),  # BN-soft
        ("act", [("acting", "E", "actor")], set()),
    ]
    # actor ET, critic TET: each printed mode and moved network against this test's own hooks and copies
    seen = spy(ns)
    s, a, r, s2 = batch()
    ns["actor_modes"], ns["critic_modes"] = "ET", "TET"
    for update, steps, args, expected in (
        (
            "update_critic",
            ["Actor-II", "Critic-III", "Critic-II"],
            (s, a, r, s2, torch.zeros(len(s), 1)),
            {"actor_target", "critic_target"},
        ),
        ("update_actor", ["Actor-I", "Critic-I"], (s,), {"critic"}),
    ):
        seen.clear()
        before = running_stats(ns)
        ns["show"](ns[update], steps, *args)
        [(name, forwards, moved_nets)] = printed(capsys.readouterr().out)
        assert name == update and [(net, mode) for _, mode, net in forwards] == [
            (net, "TE"[not train]) for net, train in seen
        ]
        assert moved_nets == moved(before, running_stats(ns)) == expected
