"""The paper's studies: LQR-v0 and Maze-v0 in ddpg_mabn.py, benchmark/studies.py and benchmark/plot.py."""

import copy
import json
import math
import re
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import tyro
from conftest import ROOT, load_script, read_json, run_cli, scalar_tags

ddpg = load_script("ddpg_mabn.py")
studies = load_script("benchmark/studies.py")
SCRIPT_MODULES = {}


def script_module(script: str):
    if script not in SCRIPT_MODULES:
        SCRIPT_MODULES[script] = ddpg if script == "ddpg_mabn.py" else load_script(script)
    return SCRIPT_MODULES[script]


# ---- LQR-v0 ----


def value_iteration(gamma: float, iterations: int) -> tuple[np.ndarray, callable]:
    """V on a state grid by value iteration over a grid of actions in the bounds, from the env's A, B, Q, R."""
    env = ddpg.LQREnv
    s = np.linspace(-3, 3, 601)
    a = np.linspace(-env.a_high, env.a_high, 201)
    S, A = np.meshgrid(s, a, indexing="ij")
    reward, s_next = -(env.Q * S**2 + env.R * A**2), env.A * S + env.B * A
    v = np.zeros_like(s)
    for _ in range(iterations):
        v = (reward + gamma * np.interp(s_next, s, v)).max(1)
    return s, lambda s_q, a_q: -(env.Q * s_q**2 + env.R * a_q**2) + gamma * np.interp(env.A * s_q + env.B * a_q, s, v)


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_lqr_riccati_matches_value_iteration(gamma):
    sol = ddpg.lqr_solution(gamma)
    s, q_vi = value_iteration(gamma, iterations=300 if gamma == 0.9 else 1000)
    grid = np.linspace(-1, 1, 21)
    S, A = np.meshgrid(grid, grid, indexing="ij")
    q_star = ddpg.lqr_q_star(S, A, gamma)
    # The bounded actions match the unconstrained optimum while |s'| <= 1/K (optimal |a| <= 1 there)
    inside = np.abs(ddpg.LQREnv.A * S + ddpg.LQREnv.B * A) <= 1 / sol["K"]
    np.testing.assert_allclose(q_vi(S, A)[inside], q_star[inside], rtol=2e-3, atol=2e-3)
    # V*(s) = max_a Q*(s, a) = -P s^2, and the best action on a fine grid is -K s
    s_test = np.array([-0.8, -0.3, 0.5, 1.0])
    a_fine = np.linspace(-1, 1, 4001)
    q = q_vi(s_test[:, None], a_fine[None, :])
    np.testing.assert_allclose(q.max(1), -sol["P"] * s_test**2, rtol=2e-3)
    np.testing.assert_allclose(a_fine[q.argmax(1)], -sol["K"] * s_test, atol=5e-3)
    # the numbers the LQREnv docstring documents
    if gamma == 0.99:
        assert sol["P"] == pytest.approx(1.4816, abs=1e-3) and sol["K"] == pytest.approx(0.5352, abs=1e-3)
    else:
        assert sol["P"] == pytest.approx(1.4599, abs=1e-3) and sol["K"] == pytest.approx(0.5111, abs=1e-3)


def test_lqr_env_is_the_system_of_the_appendix():
    env = gym.make("LQR-v0")
    obs, _ = env.reset(seed=3)
    assert -1 <= obs[0] <= 1
    s = float(obs[0])
    obs, reward, terminated, truncated, _ = env.step(np.array([0.4], np.float32))
    assert obs[0] == pytest.approx(0.9 * s + 0.4, abs=1e-6) and reward == pytest.approx(-(s**2 + 0.16), abs=1e-6)
    steps = 1
    while not (terminated or truncated):
        obs, _, terminated, truncated, _ = env.step(np.array([5.0], np.float32))  # clipped to the bound 1
        steps += 1
    assert steps == 50 and truncated and not terminated  # a truncation: the agent bootstraps through it
    assert abs(obs[0]) <= 10


def lqr_setup(critic_modes: str):
    env = gym.make("LQR-v0")
    args = ddpg.Args(env_id="LQR-v0", actor_hidden=(16,), critic_hidden=(16,), batch_size=32, critic_modes=critic_modes)
    actor = ddpg.Actor(env, args.actor_hidden, ddpg.norm_config(args, "bn"))
    qf = ddpg.Critic(env, args.critic_hidden, ddpg.norm_config(args, "bn"))
    rb = ddpg.ReplayBuffer(100, 1, 1, torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(100):
        s, a = rng.uniform(-3, 3, 1), rng.uniform(-1, 1, 1)
        rb.add(s, a, -(s[0] ** 2 + a[0] ** 2), 0.9 * s + a, False)
    return env, args, actor, qf, rb


def test_lqr_diagnostics_save_landscapes_and_move_no_statistic(tmp_path):
    env, args, actor, qf, rb = lqr_setup("TTT")
    qf.train(), actor.train()
    data = rb.sample(32)
    qf.critic_i_batch = torch.cat([data.obs, data.actions], 1)  # as a Critic-I pass leaves it
    stats = [b.clone() for b in ddpg.norm_buffers(qf) + ddpg.norm_buffers(actor)]
    metrics = ddpg.toy_diagnostics(env, actor, qf, args, torch.device("cpu"), str(tmp_path), 7)
    for before, after in zip(stats, ddpg.norm_buffers(qf) + ddpg.norm_buffers(actor), strict=True):
        assert torch.equal(before, after)
    assert set(metrics) == {"diagnostics/q_star_error", "diagnostics/policy_gain_error"}
    z = np.load(tmp_path / "lqr_landscape_7.npz")
    np.testing.assert_allclose(z["q_star"], ddpg.lqr_q_star(z["s"], z["a"], args.gamma))
    assert z["q_train"].shape == z["q_eval"].shape == (ddpg.LQR_GRID, ddpg.LQR_GRID)
    assert not np.allclose(z["q_train"], z["q_eval"])  # batch vs running statistics
    ddpg.set_mode(qf, "E")
    grid = torch.as_tensor(np.stack([z["s"].ravel(), z["a"].ravel()], 1), dtype=torch.float32)
    with torch.no_grad():
        np.testing.assert_allclose(
            qf(grid[:, :1], grid[:, 1:]).numpy().reshape(z["s"].shape), z["q_eval"], rtol=1e-5, atol=1e-5
        )
    q_star_error = np.linalg.norm(z["q_train"] - z["q_star"]) / np.linalg.norm(z["q_star"])  # Critic-I is T
    assert metrics["diagnostics/q_star_error"] == pytest.approx(q_star_error)
    gain = z["policy_s"] @ z["policy_a"] / (z["policy_s"] @ z["policy_s"])
    K = ddpg.lqr_solution(args.gamma)["K"]
    assert metrics["diagnostics/policy_gain_error"] == pytest.approx(abs(gain + K) / K)


def test_toy_diagnostics_are_empty_for_other_envs(tmp_path):
    env, args, actor, qf, rb = lqr_setup("ETT")
    args.env_id = "Pendulum-v1"
    qf.critic_i_batch = torch.zeros(4, 2)
    assert ddpg.toy_diagnostics(env, actor, qf, args, torch.device("cpu"), str(tmp_path), 1) == {}
    assert not list(tmp_path.iterdir())


# ---- Maze-v0 ----


def maze_at(x: float, y: float):
    env = ddpg.MazeEnv()
    env.reset(seed=0)
    env.pos = np.array([x, y])
    return env


def test_maze_walls_block_and_are_never_entered():
    env = maze_at(2.5, 2.5)  # below the wall row y = 3 (x = 0..4)
    for _ in range(5):
        _, _, terminated, _, _ = env.step(np.array([0.0, 1.0]))
    assert env.pos[1] == pytest.approx(2.5) and not terminated  # 2.5 + 0.5 = 3.0 is inside the wall: undone
    env = maze_at(9.75, 0.25)
    env.step(np.array([1.0, -1.0]))
    np.testing.assert_allclose(env.pos, [9.75, 0.25])  # the map's edge blocks as a wall does
    env = maze_at(5.5, 2.5)
    for _ in range(3):
        env.step(np.array([0.0, 1.0]))
    assert env.pos[1] == pytest.approx(4.0)  # the gap at x = 5 lets it through
    env = ddpg.MazeEnv()
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(3000):
        _, _, terminated, _, _ = env.step(rng.uniform(-1, 1, 2))
        assert not env.wall[env._cell(env.pos)]
        assert np.all(np.abs(env._obs()) <= 1)
        if terminated:
            env.reset()


def test_maze_death_zone_and_goal_end_the_episode():
    env = maze_at(5.5, 4.5)
    _, reward, terminated, truncated, _ = env.step(np.array([0.0, 1.0]))  # into (5, 5), a death cell
    assert terminated and not truncated and reward == pytest.approx(np.hypot(4, 5) - np.hypot(4, 4.5) - 10, abs=1e-6)
    env = maze_at(9.5, 8.5)
    _, reward, terminated, _, _ = env.step(np.array([0.0, 1.0]))  # into the goal cell (9, 9)
    assert terminated and reward == pytest.approx(0.5 + 10, abs=1e-6)
    limited = gym.make("Maze-v0")
    limited.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = limited.step(np.array([0.0, 0.0], np.float32))
        steps += 1
        assert not terminated
    assert steps == 200


def test_maze_coverage_counts_visited_free_cells_across_episodes():
    env = ddpg.MazeEnv()
    n_free = 4 * sum(len(row) - row.count("#") for row in ddpg.MAZE_LAYOUT)  # 0.5-unit grid: 4 per cell
    assert env.free_fine.sum() == n_free
    assert env.coverage() == 0
    env.reset(seed=0)
    visited = {tuple((env.pos * 2).astype(int))}
    for _ in range(15):  # right along the bottom, then up to the wall
        env.step(np.array([1.0, 0.0]))
        visited.add(tuple((env.pos * 2).astype(int)))
    for _ in range(6):
        env.step(np.array([0.0, 1.0]))
        visited.add(tuple((env.pos * 2).astype(int)))
    assert env.coverage() == pytest.approx(len(visited) / n_free)
    env.reset(seed=0)  # a new episode adds to the same count
    assert env.coverage() == pytest.approx(len(visited) / n_free)
    assert env.pos[1] < 3 and 18 <= len(visited) <= 22  # ~16 cells along y = 0.5, 4 up to the wall at y = 3


# ---- benchmark/studies.py ----

PAPER_STUDIES = {
    "critic-i": 3 * 3,
    "batch-size": 3 * 8,
    "buffer-size": 3 * 8,
    "buffer-mix": 3 * 5,
    "critic-iii": 3 * 4,
    "actor": 3 * 4 + 2 * 8 + 2 * 4,
    "dmc-norms": 8 * 3,
    "lr-adam": 3 * 12,
    "lr-sgd": 3 * 15,
    "bn-before-linear": 3 * 2 + 2,
    "crossq-critic-i": 2 * 3,
    "sdsac-critic-i": 3 * 2,
    "maze": 2,
    "lqr": 3,
}
CHECKS = {
    "lqr-modes": 9,
    "lqr-smoothing": 4,
    "maze-modes": 4,
    "maze-networks": 2,
    "pendulum-critic-i": 3,
    "pendulum-buffer-mix": 6,
    "sac-actor-walker": 4,
    "sac-hopper": 3,
    "crossq-hopper": 3,
}


def test_every_study_expands_to_its_grid_and_parses_with_each_script():
    assert set(studies.STUDIES) == set(PAPER_STUDIES) | set(CHECKS)
    assert {name for name, study in studies.STUDIES.items() if study.check} == set(CHECKS)
    parsed = {}
    for name, n_cells in (PAPER_STUDIES | CHECKS).items():
        runs = studies.expand(name)
        seeds = set(studies.STUDIES[name].seeds)
        assert len(runs) == n_cells * len(seeds) and seeds <= {1, 2, 3, 4, 5} and {r.seed for r in runs} == seeds
        assert len({r.name for r in runs}) == len(runs)  # one folder per run
        for run in runs:
            assert (ROOT / run.script).exists()
            argv = run.argv()
            key = (run.script, tuple(argv[7:]))
            if key not in parsed:
                parsed[key] = tyro.cli(script_module(run.script).Args, args=argv[1:])
            args = parsed[key]
            flags = dict(run.flags)
            assert args.total_timesteps == int(flags["total-timesteps"]) > args.learning_starts
            for flag, value in flags.items():
                field_value = getattr(args, flag.replace("-", "_"))
                if isinstance(field_value, bool):  # a boolean flag is given alone, without a value
                    assert value == "" and field_value, (name, flag)
                elif isinstance(field_value, tuple):  # a tuple's values are space-separated
                    assert field_value == tuple(type(v)(x) for v, x in zip(field_value, value.split(), strict=True)), (
                        name,
                        flag,
                    )
                else:
                    assert str(field_value) == value or field_value == type(field_value)(value), (name, flag)
    # a few cells the paper names
    mix = {r.config: dict(r.flags) for r in studies.expand("buffer-mix", seeds=(1,))}
    assert mix["Critic-I-T-buffer_2"]["critic-i-mix-ratio"] == "2" and mix["Critic-I-E"]["critic-modes"] == "ETT"
    c3 = {r.config: dict(r.flags) for r in studies.expand("critic-iii", seeds=(1,))}
    assert c3["ETE+BN-0"]["target-norm-stats"] == "frozen" and c3["ETE+BN-critic"]["target-norm-stats"] == "copy"
    assert all(f["actor-norm"] == "none" for f in c3.values())
    assert {r.env_id for r in studies.expand("dmc-norms")} == set(studies.DMC8)
    assert {r.env_id for r in studies.expand("sdsac-critic-i")} == {"ALE/Pong-v5", "ALE/Alien-v5", "ALE/Freeway-v5"}


def test_scale_shrinks_every_budget():
    full = {r.name: dict(r.flags) for r in studies.expand("crossq-critic-i", seeds=(1,))}
    small = {r.name: dict(r.flags) for r in studies.expand("crossq-critic-i", scale=0.01, seeds=(1,))}
    for name, flags in small.items():
        assert int(flags["total-timesteps"]) == int(full[name]["total-timesteps"]) // 100
        assert 0 < int(flags["learning-starts"]) < int(flags["total-timesteps"])
        assert int(flags["brn-warmup-steps"]) == 1000
        assert int(flags["total-timesteps"]) // int(flags["eval-freq"]) <= 10
    drq = dict(studies.expand("critic-i", scale=0.1, seeds=(1,))[0].flags)
    assert drq["total-timesteps"] == "310000" and drq["stddev-schedule"] == "linear(1.0,0.1,50000)"


def dry_run_commands(capsys, *cli: str) -> dict[str, list[str]]:
    """The commands `studies.py ... --dry-run` prints, by run folder name."""
    studies.main([*cli, "--dry-run", "--seeds", "1"])
    lines = capsys.readouterr().out.splitlines()
    return {Path(folder.split()[0]).name: cmd.split() for folder, cmd in zip(lines[:-1:2], lines[1::2], strict=True)}


def flag_values(argv: list[str], flag: str) -> list[str]:
    return [argv[i + 1] for i, arg in enumerate(argv) if arg == flag]


def test_quadruped_run_gets_drqv2s_100k_buffer_in_every_study(capsys, tmp_path):
    # bug caught: ENV_FLAGS left out of expand (quadruped_run trains with a 1M buffer), or merged after
    # the study's flags (the buffer-size study's sweep collapses to 100k on quadruped_run)
    commands = dry_run_commands(capsys, "dmc-norms", "--out", str(tmp_path))
    assert len(commands) == 8 * 3
    for name, argv in commands.items():
        assert flag_values(argv, "--buffer-size") == (["100000"] if "__quadruped_run__" in name else []), name
    for name in studies.STUDIES:
        for run in studies.expand(name, seeds=(1,)):
            flags = dict(run.flags)
            if run.env_id == "quadruped_run":
                expected = run.config.split("buffer")[-1] if name == "buffer-size" else "100000"
                assert flags["buffer-size"] == expected, (name, run.config)
            else:
                # (the paper's SAC cells name the authors' 1M buffer, their script's value, explicitly)
                assert name == "buffer-size" or "buffer-size" not in flags or run.script == "sac_mabn.py", (
                    name,
                    run.config,
                )
    sweep = {
        r.config: dict(r.flags)["buffer-size"]
        for r in studies.expand("buffer-size", seeds=(1,))
        if r.env_id == "quadruped_run"
    }
    assert sorted(set(sweep.values()), key=int) == ["100000", "250000", "500000", "1000000"]


def test_crossq_critic_i_runs_the_actor_in_te_as_the_authors_scripts(capsys, tmp_path):
    # bug caught: crossq-critic-i (or crossq-hopper) without --actor-modes TE: the actor would run in MA-BN's TT,
    # not the authors' TETTT / TEETT
    for study, envs in (("crossq-critic-i", 2), ("crossq-hopper", 1)):
        commands = dry_run_commands(capsys, study, "--out", str(tmp_path))
        assert len(commands) == 3 * envs
        modes = {}
        for name, argv in commands.items():
            assert flag_values(argv, "--actor-modes") == ["TE"], name
            config = name.split("__")[2]
            modes[config] = (flag_values(argv, "--critic-modes"), flag_values(argv, "--critic-i-mix-ratio"))
        assert modes == {"Critic-I-T": (["TTT"], []), "Critic-I-E": (["ETT"], []), "Critic-I-mixdata": (["TTT"], ["1"])}


def test_appendix_letters_follow_the_paper():
    # the paper's appendices: A alternative configs, B proof, C buffer mixing, D CrossQ Critic-I, E discrete,
    # F the toy LQR, G CrossQ's actor
    # bug caught: LQR called appendix G (or CrossQ's actor appendix F) in studies.py, plot.py or README.md
    assert studies.STUDIES["lqr"].paper.startswith("Appendix F (toy LQR)")
    assert "appendix G (CrossQ)" in studies.STUDIES["actor"].paper
    assert "appendix F's figures" in (ROOT / "benchmark/plot.py").read_text()
    readme = (ROOT / "README.md").read_text()
    assert "| App. F, LQR landscapes |" in readme and "CrossQ actor TT / TE / ET / Origin (App. G)" in readme
    assert (
        "| App. G, CrossQ actor TT / TE / ET / Origin |" in readme
        and "| App. D, CrossQ Critic-I T / E / mixdata |" in readme
    )
    for wrong in (
        "App. G, LQR",
        "(App. F) |",
        "Fig. 5 and App. F",
        "appendix G's figures",
        "App. F, CrossQ",
        "App. D, LQR",
    ):
        assert wrong not in readme + (ROOT / "benchmark/plot.py").read_text(), wrong


def test_issue_11_checks_have_their_settings():
    # bug caught: a Grid's own budget ignored by expand (30k-step checks run 100k or 1M), the LQR gamma left out of
    # lqr-modes, or the actor left in BN in the critic-only LQR configurations (or in maze-networks' critic-BN)
    def cells(name):
        runs = studies.expand(name, seeds=(1,))
        return {r.config: dict(r.flags) for r in runs}, {r.env_id for r in runs}, {r.script for r in runs}

    lqr, envs, scripts = cells("lqr-modes")
    assert envs == {"LQR-v0"} and scripts == {"ddpg_mabn.py"}
    assert all(f["gamma"] == dict(studies.expand("lqr", seeds=(1,))[0].flags)["gamma"] == "0.9" for f in lqr.values())
    assert all(f["total-timesteps"] == "20000" for f in lqr.values())
    assert lqr["Origin"]["actor-norm"] == lqr["Origin"]["critic-norm"] == "none"
    assert (lqr["actor-BN"]["actor-norm"], lqr["actor-BN"]["critic-norm"]) == ("bn", "none")
    critic_only = {
        c: (f["critic-modes"], f.get("target-norm-stats")) for c, f in lqr.items() if c.startswith("critic-")
    }
    assert critic_only == {
        "critic-TTT": ("TTT", None),
        "critic-ETT": ("ETT", None),
        "critic-ETE+BN-0": ("ETE", "frozen"),
        "critic-ETE+BN-soft": ("ETE", "soft"),
        "critic-ETE+BN-critic": ("ETE", "copy"),
        "critic-EEE": ("EEE", None),
    }
    assert all(lqr[c]["actor-norm"] == "none" and lqr[c]["critic-norm"] == "bn" for c in critic_only)
    assert {k: lqr["MA-BN"][k] for k in studies.MA_BN} == studies.MA_BN

    smooth, envs, _ = cells("lqr-smoothing")
    assert envs == {"LQR-v0"} and all(f["total-timesteps"] == "20000" and f["gamma"] == "0.9" for f in smooth.values())
    assert all((f["target-policy-noise"], f["target-noise-clip"]) == ("0.2", "0.5") for f in smooth.values())
    for config in ("critic-ETT", "critic-TTT", "MA-BN", "Origin"):  # the same cells as lqr-modes', smoothed
        assert {k: v for k, v in smooth[config + "+smooth"].items() if not k.startswith("target-")} == lqr[config]

    maze, envs, _ = cells("maze-modes")
    assert envs == {"Maze-v0"} and all(int(f["total-timesteps"]) >= 30_000 for f in maze.values())
    assert {c: f.get("critic-modes") for c, f in maze.items()} == {
        "Origin": None,
        "MA-BN": "ETT",
        "MA-BN-critic-ETE": "ETE",
        "MA-BN-critic-EEE": "EEE",
    }
    assert all(f["actor-modes"] == "TT" and f["actor-norm"] == "bn" for c, f in maze.items() if c != "Origin")
    networks, envs, _ = cells("maze-networks")
    assert envs == {"Maze-v0"} and all(
        f["total-timesteps"] == maze["MA-BN"]["total-timesteps"] for f in networks.values()
    )
    assert networks["actor-BN"] == maze["MA-BN"] | {"critic-norm": "none"}
    assert networks["critic-BN"] == maze["MA-BN"] | {"actor-norm": "none"}

    pendulum, envs, scripts = cells("pendulum-critic-i")
    assert envs == {"Pendulum-v1"} and scripts == {"ddpg_mabn.py"} and len(studies.expand("pendulum-critic-i")) == 15
    table_budget = {
        k: v for r in studies.expand("bn-before-linear", seeds=(1,)) if r.env_id == "Pendulum-v1" for k, v in r.flags
    }
    assert all(f["total-timesteps"] == table_budget["total-timesteps"] == "50000" for f in pendulum.values())
    assert {c: (f.get("critic-modes"), f.get("norm-position")) for c, f in pendulum.items()} == {
        "Critic-I-E": ("ETT", "before-linear"),
        "Critic-I-T": ("TTT", "before-linear"),
        "Origin": (None, None),
    }

    mix, envs, _ = cells("pendulum-buffer-mix")
    assert envs == {"Pendulum-v1"} and {c: mix[c] for c in pendulum if c != "Origin"} == {
        c: pendulum[c] for c in pendulum if c != "Origin"
    }
    assert {c: f.get("critic-i-mix-ratio") for c, f in mix.items() if f["critic-modes"] == "TTT"} == {
        "Critic-I-T": None,
        **{f"Critic-I-T-buffer_{x}": x for x in ("1", "2", "4", "8")},
    }
    assert all(f["norm-position"] == "before-linear" for f in mix.values())

    walker, envs, scripts = cells("sac-actor-walker")
    assert (
        envs == {"Walker2d-v4"}
        and scripts == {"sac_mabn.py"}
        and studies.STUDIES["sac-actor-walker"].seeds == (1, 2, 3)
    )
    assert all(
        (f["total-timesteps"], f["learning-starts"], f["eval-episodes"]) == ("15000", "5000", "5")
        for f in walker.values()
    )
    assert all(
        {k: v for k, v in f.items() if k not in ("actor-modes", "actor-norm", "eval-episodes")}
        == {k: v for k, v in studies.PAPER_SAC.items() if k not in ("actor-modes", "actor-norm", "eval-episodes")}
        | {k: f[k] for k in ("total-timesteps", "learning-starts", "eval-freq")}
        for f in walker.values()
    )
    assert {c: (f["actor-modes"], f["actor-norm"]) for c, f in walker.items()} == {
        "TT": ("TT", "bn"),
        "TE": ("TE", "bn"),
        "ET": ("ET", "bn"),
        "Origin": ("TT", "none"),
    }

    sac, envs, _ = cells("sac-hopper")
    assert envs == {"Hopper-v4"} and set(sac) == {"MA-BN", "LN", "Origin"}
    assert all((f["total-timesteps"], f["learning-starts"]) == ("30000", "5000") for f in sac.values())
    crossq, envs, _ = cells("crossq-hopper")
    assert envs == {"Hopper-v4"} and all(
        (f["total-timesteps"], f["critic-width"]) == ("30000", "256") for f in crossq.values()
    )


def test_runs_get_one_thread_and_the_dry_run_says_so(monkeypatch, tmp_path, capsys):
    # bug caught: the runner's environment without OMP_NUM_THREADS=1 (two spinning OpenMP threads per run)
    seen = {}

    class FakePopen:
        def __init__(self, argv, cwd, stdout, stderr, env, preexec_fn):
            seen.update(argv=argv, cwd=cwd, env=env, preexec_fn=preexec_fn)

        def wait(self):
            return 0

    monkeypatch.setattr(studies.subprocess, "Popen", FakePopen)
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    run = studies.expand("sac-hopper", seeds=(1,))[0]
    status = studies.Execute()(run, str(tmp_path))
    assert status.startswith("failed (exit 0")  # the fake run wrote no summary
    assert seen["env"]["OMP_NUM_THREADS"] == "1" and seen["env"]["MKL_NUM_THREADS"] == "1"
    assert seen["cwd"] == studies.run_folder(tmp_path, run) and seen["argv"][1:] == [
        str(ROOT / run.script),
        *run.argv()[1:],
    ]
    commands = dry_run_commands(capsys, "sac-hopper", "--out", str(tmp_path))
    assert all(argv[:3] == ["OMP_NUM_THREADS=1", "MKL_NUM_THREADS=1", "python"] for argv in commands.values())


def test_a_folder_made_by_another_command_is_refused_not_reused(tmp_path, capsys):
    # bug caught: a completed run skipped although it was run with other flags (e.g. --scale 0.01 results
    # silently standing in for the full budget)
    run = studies.expand("lqr", scale=0.01, seeds=(1,))[0]
    folder = studies.run_folder(tmp_path, run)
    (folder / "runs" / "r").mkdir(parents=True)
    (folder / "runs" / "r" / "summary.json").write_text('{"status": "completed"}')
    (folder / "study_run.json").write_text(json.dumps({"argv": run.argv()}))
    same = ["lqr", "--scale", "0.01", "--configs", run.config, "--seeds", "1", "--out", str(tmp_path)]
    assert studies.main(same) == {f"lqr/{run.name}": "skipped (completed)"}
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:
        studies.main(same[:1] + same[3:])  # the full budget now
    assert refused.value.code == 2
    err = capsys.readouterr().err
    assert (
        "1 run folders hold runs of another command" in err
        and "--total-timesteps 200 " in err
        and "use another --out" in err
    )
    studies.main(same[:1] + same[3:] + ["--dry-run"])
    assert "[made by another command: refused]" in capsys.readouterr().out


def table_cells(markdown: str, env_id: str) -> tuple[list[str], list[str]]:
    lines = markdown.splitlines()
    header = next(line for line in lines if line.startswith("| env |"))
    row = next(line for line in lines if line.startswith(f"| {env_id} |"))
    return [c.strip() for c in header.strip("|").split("|")][1:], [c.strip() for c in row.strip("|").split("|")][1:]


def test_tiny_study_end_to_end_resumes_and_plots(tmp_path):
    out = tmp_path / "results"
    tiny = {"actor-hidden": "8 8", "critic-hidden": "8 8", "batch-size": "16", "eval-episodes": "2"}
    tiny |= {"total-timesteps": "200", "learning-starts": "20", "eval-freq": "40"}
    cli = ["lqr", "maze", "--configs", "TTT", "ETT", "MA-BN", "--seeds", "1", "2", "--workers", "3", "--out", str(out)]
    cli += [arg for flag, value in tiny.items() for arg in ("--set", f"{flag}={value}")]
    first = run_cli("benchmark/studies.py", *cli, cwd=tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    assert "6 runs: 0 already done (skipped), 6 run or submitted, 0 failed" in first.stdout
    assert sum(line.endswith(": completed") for line in first.stdout.splitlines()) == 6  # each run's line, as it ended
    summaries = sorted(out.glob("*/*/runs/*/summary.json"))
    assert len(summaries) == 6 and all(read_json(p)["status"] == "completed" for p in summaries)
    stamps = {p: p.stat().st_mtime_ns for p in summaries}
    again = run_cli("benchmark/studies.py", *cli, cwd=tmp_path)
    assert again.returncode == 0 and "6 runs: 6 already done (skipped)" in again.stdout
    assert {p: p.stat().st_mtime_ns for p in sorted(out.glob("*/*/runs/*/summary.json"))} == stamps

    lqr_run = next(p.parent for p in summaries if "LQR-v0__TTT__1" in str(p))
    assert list(lqr_run.glob("lqr_landscape_*.npz"))
    tags = scalar_tags(lqr_run)
    assert (
        "diagnostics/q_star_error" in tags
        and "diagnostics/policy_gain_error" in tags
        and "eval/episodic_return" in tags
    )
    maze_run = next(p.parent for p in summaries if "Maze-v0" in str(p))
    coverage = [v for _, v in scalar_tags(maze_run)["diagnostics/coverage"]]
    assert 0 < coverage[0] <= coverage[-1] <= 1  # the training episodes' coverage only grows

    plotted = run_cli("benchmark/plot.py", str(out), "--last", "1", cwd=tmp_path)
    assert plotted.returncode == 0, plotted.stderr
    plots = out / "plots"
    for png in (
        "lqr__ddpg_mabn__rewards.png",
        "lqr__lqr.png",
        "lqr__lqr_landscapes.png",
        "maze__maze.png",
        "maze__ddpg_mabn__rewards.png",
    ):
        assert (plots / png).stat().st_size > 10_000
    configs, cells = table_cells((plots / "table.md").read_text(), "LQR-v0")
    means = {}
    for config, cell in zip(configs, cells, strict=True):
        finals = [read_json(p)["final_eval_return"] for p in summaries if f"LQR-v0__{config}__" in str(p)]
        mean, std = map(float, re.findall(r"-?\d+\.\d+", cell)[:2])
        assert mean == pytest.approx(np.mean(finals), abs=0.006) and std == pytest.approx(np.std(finals), abs=0.006)
        means[config] = (mean, cell.startswith("**"))
    best = max(means, key=lambda c: means[c][0])
    assert [c for c, (_, bold) in means.items() if bold] == [best]


@pytest.mark.parametrize("workers", [2, 3])
def test_each_run_is_reported_as_it_ends_not_at_the_end_of_the_study(monkeypatch, tmp_path, capsys, workers):
    # bugs caught: submit() waiting on the jobs in submission order (job.result() one after the other), so a run that
    # ends early is printed only once every run before it has ended: a long study says nothing of its finished runs;
    # (workers 2) a job that ends while the others wait for a free worker dropped from the report
    transcript = []  # stdout, with a mark where each job ended

    class FakeJob:  # ends once its done() has been asked `polls` times, as a local submitit job whose process exits
        def __init__(self, config: str, polls: int, status: str):
            self.config, self.polls, self.status = config, polls, status

        def done(self) -> bool:
            self.polls -= 1
            if self.polls == 0:
                transcript.extend([*capsys.readouterr().out.splitlines(), f"<{self.config} ended>"])
            return self.polls <= 0

        def result(self) -> str:
            while not self.done():
                pass
            if self.status == "crash":
                raise RuntimeError("killed by the OOM killer\nmore")
            return self.status

    class FakeExecutor:
        def submit(self, fn, run, out):
            return FakeJob(
                run.config, *{"TTT": (50, "completed"), "ETT": (3, "diverged"), "Origin": (5, "crash")}[run.config]
            )

    monkeypatch.setattr(studies, "make_executor", lambda out, cluster: FakeExecutor())
    monkeypatch.setattr(studies, "LOCAL_POLL_S", 0)
    results = studies.main(["lqr", "--seeds", "1", "--workers", str(workers), "--out", str(tmp_path)])
    transcript += capsys.readouterr().out.splitlines()
    line = {
        "TTT": "lqr/ddpg__LQR-v0__TTT__1: completed",
        "ETT": "lqr/ddpg__LQR-v0__ETT__1: diverged",
        "Origin": "lqr/ddpg__LQR-v0__Origin__1: failed (RuntimeError: killed by the OOM killer)",
    }
    assert results == dict(s.split(": ", 1) for s in line.values())
    # TTT, submitted first, ends last: ETT's and Origin's lines come out while it still runs; with 2 workers Origin
    # starts once ETT has ended
    started = {config: f"lqr/ddpg__LQR-v0__{config}__1: started" for config in ("TTT", "ETT", "Origin")}
    ett_ends = ["<ETT ended>", line["ETT"]]
    assert transcript == [
        *(
            [started["TTT"], started["ETT"], started["Origin"], *ett_ends]
            if workers == 3
            else [started["TTT"], started["ETT"], *ett_ends, started["Origin"]]
        ),
        "<Origin ended>",
        line["Origin"],
        "<TTT ended>",
        line["TTT"],
        "3 runs: 0 already done (skipped), 2 run or submitted, 1 failed",
    ]


def test_a_job_that_raised_is_reported_with_the_error_it_raised(tmp_path):
    # bug caught: submitit's FailedJobError reported by its first line ("Job (task=0) failed during processing with
    # trace:"), which hides why the job failed (e.g. submitit giving up on a run after too many time limits)
    import submitit

    executor = submitit.AutoExecutor(folder=tmp_path / "%j", cluster="local")
    job = executor.submit(int, "12 steps")  # raises in the job, as submitit's own UncompletedJobError does
    assert (
        studies.job_status(job)
        == "failed (FailedJobError: ValueError: invalid literal for int() with base 10: '12 steps')"
    )


def test_slurm_watch_says_pending_running_requeued_and_fails_a_job_that_slurm_ended(monkeypatch, tmp_path, capsys):
    # bugs caught: a requeue not said (squeue's restart count ignored: a job preempted between two looks reads as
    # running all along); a job that SLURM ended without a result (scancel, a node failure) waited on forever,
    # as submitit's done() does where sacct does not answer; squeue's one missing answer taken for an end
    looks = iter(
        [
            {"7_0": ("PENDING", 0, "Priority"), "7_1": ("PENDING", 0, "JobArrayTaskLimit")},
            {"7_0": ("RUNNING", 0, "None"), "7_1": ("PENDING", 0, "JobArrayTaskLimit")},
            None,  # slurmctld restarting
            {"7_0": ("RUNNING", 1, "None"), "7_1": ("RUNNING", 0, "None")},
            {"7_0": ("COMPLETING", 1, "None"), "7_1": ("CANCELLED", 0, "None")},
            {"7_0": ("COMPLETED", 1, "None")},  # 7_1 no longer listed
        ]
    )
    monkeypatch.setattr(studies, "squeue_states", lambda: next(looks))
    monkeypatch.setattr(studies, "RESULT_GRACE_S", 0)

    class FakeJob:
        def __init__(self, job_id: str):
            self.job_id = job_id
            self.paths = type(
                "Paths", (), {"result_pickle": tmp_path / f"{job_id}.pkl", "stderr": tmp_path / f"{job_id}.err"}
            )

        def result(self) -> str:
            return "completed"

    watch = studies.SlurmWatch({"s/a": FakeJob("7_0"), "s/b": FakeJob("7_1")})
    ended = [watch.poll() for _ in range(4)]
    (tmp_path / "7_0.pkl").touch()  # job 7_0's result, as its job writes it
    ended.append(watch.poll())
    assert ended == [
        {},
        {},
        {},
        {},
        {
            "s/a": "completed",
            "s/b": f"failed (SLURM job 7_1 ended CANCELLED without a result; see {tmp_path / '7_1.err'})",
        },
    ]
    assert not watch.jobs
    assert capsys.readouterr().out.splitlines() == [
        "s/a: pending (job 7_0; Priority)",
        "s/b: pending (job 7_1; JobArrayTaskLimit)",
        "s/a: running (job 7_0)",
        "s/a: requeued, running (job 7_0, restart 1)",
        "s/b: running (job 7_1)",
    ]


def test_table_marks_diverged_runs_and_bolds_the_best(tmp_path):
    plot = load_script("benchmark/plot.py")

    def run(config: str, seed: int, returns: list[float], status: str = "completed"):
        steps = np.arange(1, len(returns) + 1) * 10
        scalars = {plot.EVAL: (steps, np.array(returns))}
        return plot.RunData(tmp_path, "s", "ddpg_mabn.py", "Pendulum-v1", config, seed, status, returns[-1], scalars)

    runs = [
        run("A", 1, [0, 4, 6]),
        run("A", 2, [0, 2, 2]),
        run("B", 1, [0, -1, -3], "diverged"),
        run("B", 2, [1, 1, 1]),
    ]
    configs, cells = table_cells(plot.table(runs, last=2), "Pendulum-v1")
    assert configs == ["A", "B"]
    assert cells[0] == "**3.50 ± 1.50**"  # per run mean of the last 2: 5 and 2
    assert cells[1] == "-0.50 ± 1.50 † 1/2"  # the diverged run stays in: -2 and 1
    fig, axes = plot.panels(1)
    assert plot.plot_curves(axes[0, 0], {"A": runs[:2], "B": runs[2:]}, plot.EVAL)
    assert any(line.get_marker() == "x" for line in axes[0, 0].lines)  # the divergence is marked


def fake_run(
    root: Path,
    study: str,
    script: str,
    env_id: str,
    config: str,
    seed: int,
    scalars: dict,
    status="completed",
    sweep=None,
    flags=(),
):
    """A run folder as studies.py leaves it, with tiny TensorBoard events: scalars = tag -> list of (step, value)."""
    from torch.utils.tensorboard import SummaryWriter

    folder = root / study / f"{script.removesuffix('_mabn.py')}__{env_id}__{config}__{seed}"
    run_dir = folder / "runs" / f"{env_id}__{config}__{seed}__1"
    writer = SummaryWriter(str(run_dir))
    for tag, points in scalars.items():
        for step, value in points:
            writer.add_scalar(tag, value, step)
    writer.close()
    (run_dir / "config.json").write_text(
        json.dumps({"script": script, "args": {"env_id": env_id, "exp_name": config, "seed": seed}})
    )
    (run_dir / "summary.json").write_text(
        json.dumps({"status": status, "final_eval_return": scalars.get("eval/episodic_return", [(0, 0)])[-1][1]})
    )
    spec = {"study": study, "config": config, "flags": [list(f) for f in flags], "sweep": sweep, "argv": []}
    (folder / "study_run.json").write_text(json.dumps(spec))


def test_plot_sweep_a_diff_and_summary_from_fake_runs(tmp_path, monkeypatch):
    # bugs caught: the sweep's x read from another flag or its series not split per mode (Critic-I-T and
    # Critic-I-E in one line); the summary's converged return over every evaluation instead of the last 5,
    # the LQR errors' first value instead of the final one; the a_diff figure not drawn
    plot = load_script("benchmark/plot.py")
    figures = {}  # file name -> every line's data, and the legend's lines by label
    save = plot.save

    def spy_save(fig, path):
        lines = [line.get_xydata().copy() for ax in fig.axes for line in ax.lines]
        legend = {
            label: (h[0] if isinstance(h, tuple) else h).get_xydata().copy()
            for ax in fig.axes
            for h, label in zip(*ax.get_legend_handles_labels(), strict=True)
        }
        figures[path.name] = (lines, legend)
        return save(fig, path)

    monkeypatch.setattr(plot, "save", spy_save)
    root = tmp_path / "results"

    def evals(final):
        return [(i * 10, v) for i, v in enumerate([-100.0, -50.0, final - 2, final - 1, final, final + 1, final + 2])]

    returns = {}
    for mode in ("T", "E"):
        for batch in ("128", "512"):
            for seed in (1, 2):
                final = {"T": 10.0, "E": 30.0}[mode] + int(batch) / 64 + seed  # last 5 mean = final
                returns[(mode, batch, seed)] = final
                config = f"Critic-I-{mode}-batch{batch}"
                scalars = {
                    plot.EVAL: evals(final),
                    "diagnostics/a_mean_diff": [(10, 0.5), (20, 0.25)],
                    "diagnostics/a_var_diff": [(10, 0.1), (20, 0.2)],
                }
                flags = (("total-timesteps", "70"), ("batch-size", batch), ("critic-modes", mode + "TT"))
                fake_run(
                    root,
                    "batch-size",
                    "drqv2_mabn.py",
                    "hopper_hop",
                    config,
                    seed,
                    scalars,
                    sweep="batch-size",
                    flags=flags,
                )
    for config, errors in (("TTT", (0.9, 0.8, 0.7)), ("ETT", (0.9, 0.2, 0.1))):
        for seed in (1, 2):
            scalars = {
                plot.EVAL: evals(-seed),
                "diagnostics/q_star_error": [(10 * i, e * seed) for i, e in enumerate(errors)],
            }
            scalars["diagnostics/policy_gain_error"] = [(10 * i, e / 10) for i, e in enumerate(errors)]
            fake_run(
                root,
                "lqr",
                "ddpg_mabn.py",
                "LQR-v0",
                config,
                seed,
                scalars,
                status="diverged" if (config, seed) == ("TTT", 2) else "completed",
            )
    written = {p.name for p in plot.main([str(root)])}
    assert {
        "batch-size__drqv2_mabn__sweep.png",
        "batch-size__drqv2_mabn__a_diff.png",
        "summary.md",
        "lqr__lqr.png",
    } <= written
    assert "lqr__ddpg_mabn__sweep.png" not in written  # lqr is not a sweep
    # the sweep figure: one line per Critic-I mode, x = the batch sizes, y = the mean over seeds of the last-5 means
    lines = figures["batch-size__drqv2_mabn__sweep.png"][1]
    assert set(lines) == {"Critic-I-T (2 seeds)", "Critic-I-E (2 seeds)"}
    for m in ("T", "E"):
        expected = [[int(b), np.mean([returns[(m, b, s)] for s in (1, 2)])] for b in ("128", "512")]
        np.testing.assert_allclose(lines[f"Critic-I-{m} (2 seeds)"], expected)
    a_diff = figures["batch-size__drqv2_mabn__a_diff.png"][0]
    assert any(np.allclose(xy, [[10, 0.5], [20, 0.25]]) for xy in a_diff) and any(
        np.allclose(xy, [[10, 0.1], [20, 0.2]]) for xy in a_diff
    )

    summary = (root / "plots" / "summary.md").read_text()
    assert "| env | config | n | diverged | eval return |\n" in summary  # no diagnostic column where none is logged
    assert "| env | config | n | diverged | eval return | q_star_error | policy_gain_error |\n" in summary
    rows = {}
    for line in summary.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if line.startswith("| ") and cells[0] in ("hopper_hop", "LQR-v0"):
            rows[cells[1]] = cells[2:]
    n, diverged, ret = rows["Critic-I-E-batch512"][:3]
    assert (n, diverged) == ("2", "0") and ret == f"{np.mean([returns[('E', '512', s)] for s in (1, 2)]):.2f} ± 0.50"
    assert rows["TTT"][:2] == ["2", "1"] and rows["TTT"][2] == "-1.50 ± 0.50"
    # final values, not first
    assert rows["TTT"][3:] == ["1.05 ± 0.35", "0.07 ± 0"] and rows["ETT"][3:] == ["0.15 ± 0.05", "0.01 ± 0"]
    assert (
        plot.series_label("MA-BN-lr1e-4", "1e-4") == "MA-BN"
        and plot.series_label("Critic-I-T-buffer100000", "100000") == "Critic-I-T"
    )


def test_plot_leaves_unfinished_runs_out_and_names_them(tmp_path):
    # bugs caught: a run still in progress (no summary.json) or interrupted counted in n and in the
    # mean, as the first session's summary.md did ("n=4" with one run mid-way); the note missing
    plot = load_script("benchmark/plot.py")
    root = tmp_path / "results"
    evals = lambda v: [(10, v), (20, v)]  # noqa: E731
    fake_run(root, "lqr", "ddpg_mabn.py", "LQR-v0", "TTT", 1, {plot.EVAL: evals(-1.0)})
    fake_run(root, "lqr", "ddpg_mabn.py", "LQR-v0", "TTT", 2, {plot.EVAL: evals(-3.0)}, status="diverged")
    fake_run(root, "lqr", "ddpg_mabn.py", "LQR-v0", "TTT", 3, {plot.EVAL: evals(-100.0)}, status="interrupted")
    fake_run(root, "lqr", "ddpg_mabn.py", "LQR-v0", "TTT", 4, {plot.EVAL: evals(-200.0)})
    (root / "lqr" / "ddpg__LQR-v0__TTT__4" / "runs" / "LQR-v0__TTT__4__1" / "summary.json").unlink()  # still running

    def row(summary_md: str) -> list[str]:
        line = next(li for li in summary_md.splitlines() if li.startswith("| LQR-v0 | TTT |"))
        return [c.strip() for c in line.strip("|").split("|")][2:5]

    plot.main([str(root)])
    summary = (root / "plots" / "summary.md").read_text()
    assert row(summary) == ["2", "1", "-2.00 ± 1.00"]
    assert "2 unfinished run(s) left out: lqr/TTT/seed 3 (interrupted), lqr/TTT/seed 4 (running)" in summary
    assert "2 unfinished run(s) left out" in (root / "plots" / "table.md").read_text()
    plot.main([str(root), "--include-unfinished"])
    assert row((root / "plots" / "summary.md").read_text())[:2] == ["4", "1"]
    fake_run(root, "lqr", "ddpg_mabn.py", "LQR-v0", "ETT", 1, {plot.EVAL: evals(-7.0)})
    plot.main([str(root), "--configs", "ETT"])  # bug caught: --configs ignored
    assert "| LQR-v0 | TTT |" not in (root / "plots" / "summary.md").read_text()


def test_critic_iii_check_compares_the_target_in_t_and_e_and_moves_no_statistic():
    # bugs caught: the check's T pass left moving the target critic's running statistics (every later figure shifts),
    # Critic-III's T and E swapped, T@(s,a) normalizing with Critic-III's own batch instead of the reference one
    check = load_script("benchmark/critic_iii_check.py")
    ddpg = check.load_ddpg()
    args = ddpg.Args(
        env_id="LQR-v0", actor_norm="none", critic_norm="bn", critic_hidden=(16,), actor_hidden=(8,), batch_size=32
    )
    env = ddpg.make_env("LQR-v0", 0)
    torch.manual_seed(0)
    actor, qf = (
        ddpg.Actor(env, args.actor_hidden, ddpg.norm_config(args, "none")),
        ddpg.Critic(env, args.critic_hidden, ddpg.norm_config(args, "bn")),
    )
    with torch.no_grad():
        for name, b in qf.named_buffers():
            if "running" in name:
                b.add_(torch.rand_like(b))
    before = copy.deepcopy(qf.state_dict())
    # batches of other statistics
    s, s2, a = torch.rand(32, 1) * 6 - 2, torch.rand(32, 1) * 2 - 1, torch.rand(32, 1) * 0.2
    out = check.check_batch(ddpg, args, actor, qf, s, s2, a)
    for k, v in qf.state_dict().items():
        torch.testing.assert_close(v, before[k])
    with torch.no_grad():
        a2 = actor(s2)
        q_star = torch.as_tensor(ddpg.lqr_q_star(s2[:, 0].numpy(), a2[:, 0].numpy(), args.gamma))
        err = {}
        for letter in ("T", "E"):
            ddpg.set_mode(qf, letter)
            err[letter] = float((qf(s2, a2) - q_star).norm() / q_star.norm())
            qf.load_state_dict(before)
    assert out["target err T"] == pytest.approx(err["T"], rel=1e-5) and out["target err E"] == pytest.approx(
        err["E"], rel=1e-5
    )
    assert err["T"] != pytest.approx(err["E"], rel=1e-3)
    same = check.check_batch(ddpg, args, actor, qf, s2, s2, a2)  # Critic-II's batch = Critic-III's: T@(s,a) = T
    assert same["target err T@(s,a)"] == pytest.approx(same["target err T"], rel=1e-5)
    assert out["target err T@(s,a)"] != pytest.approx(out["target err T"], rel=1e-3)
    assert check.condition(torch.cat([s, 2 * s + 1], 1)) < 1e-5 < check.condition(torch.cat([s, a], 1))


def test_permutation_test_counts_the_splits_and_summary_reports_it(tmp_path):
    # bugs caught: a one-sided count (p halved where b's mean is above a's), `>` for `>=` (the observed split
    # itself not counted: p = 0 for fully separated groups), the p-value of a metric computed from another
    # metric's values, the baseline tested against itself
    plot = load_script("benchmark/plot.py")
    # 2 vs 2, fully separated: of the 6 splits, {0,1}|{10,11} and its mirror differ by 10, the rest by <= 1
    assert plot.permutation_p([0.0, 1.0], [10.0, 11.0]) == pytest.approx(2 / 6)
    assert plot.permutation_p([10.0, 11.0], [0.0, 1.0]) == pytest.approx(2 / 6)
    assert plot.permutation_p([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 1.0
    # by hand: a = [0, 3], b = [1, 2] have equal means, so every split counts
    assert plot.permutation_p([0.0, 3.0], [1.0, 2.0]) == 1.0
    # random splits beyond max_splits agree with the exact count: 6 vs 6 (924 splits) with an obvious shift
    a, b = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5], [2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    exact = plot.permutation_p(a, b)
    assert plot.permutation_p(a, b, max_splits=500) == pytest.approx(exact, abs=0.01)

    root = tmp_path / "results"
    evals = lambda v: [(10, v), (20, v)]  # noqa: E731
    for seed, (ret, cov) in enumerate(((1.0, 0.5), (2.0, 0.5), (3.0, 0.6)), 1):
        fake_run(
            root,
            "maze",
            "ddpg_mabn.py",
            "Maze-v0",
            "Origin",
            seed,
            {plot.EVAL: evals(ret), "diagnostics/coverage": [(20, cov)]},
        )
    for seed, (ret, cov) in enumerate(((11.0, 0.5), (12.0, 0.6), (13.0, 0.5)), 1):
        fake_run(
            root,
            "maze",
            "ddpg_mabn.py",
            "Maze-v0",
            "MA-BN",
            seed,
            {plot.EVAL: evals(ret), "diagnostics/coverage": [(20, cov)]},
        )
    plot.main([str(root), "--baseline", "Origin"])
    summary = (root / "plots" / "summary.md").read_text()
    assert "| config | n | p, eval return | 95% CI, eval return | p, coverage | 95% CI, coverage |" in summary
    row = next(li for li in summary.splitlines() if li.startswith("| MA-BN | 3 vs 3 |"))
    p_return, _, p_cov, _ = (c.strip() for c in row.strip("|").split("|")[2:])
    assert float(p_return) == pytest.approx(2 / 20)  # fully separated: the observed split and its mirror
    assert float(p_cov) == pytest.approx(1.0)  # equal means
    assert "| Origin | 3 vs 3 |" not in summary


def test_bootstrap_interval_of_the_difference_by_hand_and_in_summary(tmp_path, capsys):
    # bugs caught: the baseline's mean minus the configuration's (the interval's sign flipped), both sides drawn
    # from the pooled runs (a permutation's interval, around 0), another level than 95%, the interval of a metric
    # computed from another metric's values, the tests not printed
    plot = load_script("benchmark/plot.py")
    # by hand, 2 vs 2: each side's resampled mean is its low value, its midpoint or its high value with
    # probabilities 1/4, 1/2, 1/4, so the extreme differences -11 and -9 each have 1/16 > 2.5%
    assert plot.bootstrap_ci([0.0, 1.0], [10.0, 11.0]) == pytest.approx((-11.0, -9.0))
    assert plot.bootstrap_ci([10.0, 11.0], [0.0, 1.0]) == pytest.approx((9.0, 11.0))
    # by hand, 3 vs 3, [11, 12, 13] against [1, 2, 3]: the difference is 10 + (S1 - S2) / 3, S1 and S2 the sums of
    # 3 draws from {1, 2, 3}, whose 27 draws give sums 3..9 with counts 1, 3, 6, 7, 6, 3, 1. P(S1 - S2 <= -5) =
    # (1 + 6) / 729 < 2.5% < P(S1 - S2 <= -4) = 28 / 729, so the interval is 10 -+ 4/3 (and 10 -+ 1 at 90%,
    # P(S1 - S2 <= -3) = 84 / 729 > 5%)
    assert plot.bootstrap_ci([11.0, 12.0, 13.0], [1.0, 2.0, 3.0]) == pytest.approx((10 - 4 / 3, 10 + 4 / 3))
    assert plot.bootstrap_ci([11.0, 12.0, 13.0], [1.0, 2.0, 3.0], level=0.9) == pytest.approx((9.0, 11.0))
    assert all(map(math.isnan, plot.bootstrap_ci([1.0], [2.0, 3.0])))  # one run: nothing to resample

    root = tmp_path / "results"
    evals = lambda v: [(10, v), (20, v)]  # noqa: E731
    cells = {"Origin": ((1.0, 2.0, 3.0), (0.1, 0.1, 0.4)), "MA-BN": ((11.0, 12.0, 13.0), (0.2, 0.2, 0.2))}
    for config, (returns, coverages) in cells.items():
        for seed, (ret, cov) in enumerate(zip(returns, coverages, strict=True), 1):
            scalars = {plot.EVAL: evals(ret), "diagnostics/coverage": [(20, cov)]}
            fake_run(root, "maze", "ddpg_mabn.py", "Maze-v0", config, seed, scalars)
    plot.main([str(root), "--baseline", "Origin"])
    summary = (root / "plots" / "summary.md").read_text()
    row = next(li for li in summary.splitlines() if li.startswith("| MA-BN | 3 vs 3 |"))
    _, ci_return, _, ci_cov = (c.strip() for c in row.strip("|").split("|")[2:])
    assert ci_return == "[8.67, 11.33]"
    # coverage: 0.2 against [0.1, 0.1, 0.4] (mean 0.2): the baseline's resampled mean is 0.4 with probability
    # 1/27 > 2.5% and 0.1 with 8/27, so the interval is [0.2 - 0.4, 0.2 - 0.1]
    assert ci_cov == "[-0.2, 0.1]"
    assert row in capsys.readouterr().out


def test_summary_train_return_averages_the_episodes_of_the_last_window(tmp_path):
    # bugs caught: the window counted from the first step instead of the run's end, episodes ending
    # exactly at the window's start left out (> for >=), the column missing from the permutation tests
    plot = load_script("benchmark/plot.py")
    root = tmp_path / "results"
    for config, shift in (("Origin", 0.0), ("LN", 100.0)):
        for seed in (1, 2):
            episodes = [(s, float(s) + shift + seed) for s in (1000, 2000, 4000, 5000, 6000)]  # the run ends at 6000
            fake_run(
                root, "hop", "sac_mabn.py", "Hopper-v4", config, seed, {plot.EVAL: [(6000, 1.0)], plot.TRAIN: episodes}
            )
            summary_path = next((root / "hop").glob(f"*{config}__{seed}/runs/*/summary.json"))
            summary_path.write_text(json.dumps(json.loads(summary_path.read_text()) | {"steps": 6000}))
    plot.main([str(root), "--train-window", "2000", "--baseline", "Origin"])
    summary = (root / "plots" / "summary.md").read_text()
    assert "| env | config | n | diverged | eval return | train return, last 2000 steps |" in summary
    row = next(li for li in summary.splitlines() if li.startswith("| Hopper-v4 | LN |"))
    # episodes at 4000, 5000, 6000: mean 5000 + 100 + seed, seeds 1 and 2
    assert [c.strip() for c in row.strip("|").split("|")][5] == "5101.50 ± 0.50"
    window = "train return, last 2000 steps"
    assert f"| config | n | p, eval return | 95% CI, eval return | p, {window} | 95% CI, {window} |" in summary
    origin_1 = next(r for r in plot.load_runs(root / "hop") if (r.config, r.seed) == ("Origin", 1))
    assert plot.train_return(origin_1, 10_000) == pytest.approx(3600 + 1)  # all five episodes


def test_plot_compare_joins_the_roots_study_and_groups_set_the_lqr_rows(tmp_path, monkeypatch, capsys):
    # bugs caught: --compare's runs dropped, or left in their own study (a figure of their own, no test against the
    # root's configurations, as lqr_smoothing.png first lacked the unsmoothed cells); --groups ignored (every
    # configuration in every row) or a configuration changing color between rows; the cost panel plotting the
    # return itself (negative, so nothing on its log axis); the same run counted twice from two folders
    plot = load_script("benchmark/plot.py")
    figures = {}  # file name -> per axes, its labelled lines as (label, color, xy)
    save = plot.save

    def spy_save(fig, path):
        figures[path.name] = [
            [
                (line.get_label(), line.get_color(), line.get_xydata().copy())
                for line in ax.lines
                if not line.get_label().startswith("_")
            ]
            for ax in fig.axes
        ]
        return save(fig, path)

    monkeypatch.setattr(plot, "save", spy_save)
    runs = {("smooth", "ETT+smooth"): 1.0, ("modes", "ETT"): 10.0, ("modes", "TTT"): 100.0, ("modes", "Origin"): 0.01}
    for (study, config), error in runs.items():
        for seed in (1, 2):
            scalars = {
                plot.EVAL: [(10, -2 * error * seed), (20, -error * seed)],
                "diagnostics/q_star_error": [(10, 2 * error * seed), (20, error * seed)],
                "diagnostics/policy_gain_error": [(10, 0.5), (20, 0.4)],
            }
            fake_run(tmp_path / study, study, "ddpg_mabn.py", "LQR-v0", config, seed, scalars)
    argv = [
        str(tmp_path / "smooth" / "smooth"),
        "--compare",
        str(tmp_path / "modes" / "modes"),
        "--configs",
        "ETT",
        "ETT+smooth",
        "TTT",
    ]
    written = {p.name for p in plot.main([*argv, "--groups", "ETT,ETT+smooth", "TTT", "--baseline", "ETT"])}
    assert "smooth__lqr.png" in written and "modes__lqr.png" not in written
    axes = figures["smooth__lqr.png"]  # two rows of (Q* error, gain error, cost, legend)
    assert [label for label, _, _ in axes[0]] == ["ETT (2 seeds)", "ETT+smooth (2 seeds)"]  # in the group's order
    assert [label for label, _, _ in axes[4]] == ["TTT (2 seeds)"]
    colors = {label: color for ax in axes for label, color, _ in ax}
    assert all(colors[label] == color for ax in axes for label, color, _ in ax) and len(set(colors.values())) == 3
    ett = {label: xy for label, _, xy in axes[0]}["ETT (2 seeds)"]
    np.testing.assert_allclose(ett, [[10, 2 * 10 * 1.5], [20, 10 * 1.5]])  # the mean over seeds 1 and 2
    cost = {label: xy for label, _, xy in axes[2]}["ETT (2 seeds)"]
    np.testing.assert_allclose(cost, [[10, 2 * 10 * 1.5], [20, 10 * 1.5]])  # -return
    summary = (tmp_path / "smooth" / "smooth" / "plots" / "summary.md").read_text()
    assert "| LQR-v0 | ETT | 2 | 0 |" in summary and "| LQR-v0 | Origin |" not in summary
    # the test against ETT, from the compared folder: seeds 1, 2 at 1, 2 against 10, 20, fully split: 2 of C(4, 2)
    assert re.search(r"\| ETT\+smooth \| 2 vs 2 \| 0\.333 \| \[[^]]+\] \| 0\.333 \|", summary)
    fake_run(tmp_path / "smooth", "smooth", "ddpg_mabn.py", "LQR-v0", "Origin", 1, {plot.EVAL: [(10, -1.0)]})
    with pytest.raises(SystemExit):  # Origin's seed 1 in both folders
        plot.main([*argv[:3], "--configs", "Origin"])
    assert (
        "runs of the same configuration and seed in two folders: [('ddpg_mabn.py', 'LQR-v0', 'Origin', 1)]"
        in capsys.readouterr().err
    )
    with pytest.raises(SystemExit):  # a group names a configuration no run has
        plot.main([*argv, "--groups", "ETT,ETT-smooth"])
    assert "--groups: no run of ETT-smooth" in capsys.readouterr().err
