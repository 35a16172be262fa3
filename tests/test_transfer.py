"""Generated worlds, multi-map runs and evaluation on other worlds (env=generated, env=multi,
`python -m hybridq.evaluate RUN_DIR ENV_OVERRIDES`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hybridq import evaluate as evaluate_cli
from hybridq.config.schema import ConfigError, compose_config, validate
from hybridq.planning.astar import astar
from hybridq.planning.baselines import bfs_distances
from hybridq.train import train
from hybridq.world.choices import STYLES
from hybridq.world.env_configs import load_env, scenario_from_env_config
from hybridq.world.generator import generate_scenarios

FAST = ["progress_bar=false", "plots=false", "eval_every=0"]


def test_generated_worlds_are_valid_and_seeded():
    worlds = generate_scenarios(16, size=(10, 30), seed=5)
    assert [w.name.split("-")[1] for w in worlds] == [STYLES[i % len(STYLES)] for i in range(16)]
    for w in worlds:
        assert 10 <= w.height <= 30 and 10 <= w.width <= 30
        d = bfs_distances(w.blocked, [w.start])
        assert d[w.goal] >= (w.height + w.width) // 2  # reachable, and far
        route = set(astar(w.blocked, w.start, w.goal))
        assert 1 <= len(w.movers) <= 6
        for mv in w.movers:
            cells = set(mv.patrol_cells)
            assert route & cells  # across the route
            assert w.start not in cells and w.goal not in cells
            assert not any(w.blocked[c] for c in cells)
    again = generate_scenarios(16, size=(10, 30), seed=5)
    assert all(np.array_equal(a.blocked, b.blocked) and a.movers == b.movers
               for a, b in zip(worlds, again, strict=True))  # fmt: skip
    other = generate_scenarios(16, size=(10, 30), seed=6)
    assert any(not np.array_equal(a.blocked, b.blocked) for a, b in zip(worlds, other, strict=True))


def test_generated_env_config_keys_and_errors():
    cfg = compose_config(["env=generated", "env.num_maps=6", "env.styles=[open,aisles]"])
    worlds = scenario_from_env_config(cfg.env)
    assert [w.name.split("-")[1] for w in worlds] == ["open", "aisles"] * 3
    for bad, key in (("env.styles=[caves]", "env.styles"), ("env.size=[40,12]", "env.size")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            validate(compose_config(["env=generated", bad]))


def test_multi_trains_one_table_on_every_member_world(tmp_path):
    cfg = compose_config(
        ["env=multi", "env.members=[dynamic5x16,movingai_room32,static8]", "agent.episodes=300"]
        + ["num_envs=32", "eval_episodes=8", *FAST]
    )
    members = [*load_env("dynamic5x16"), *load_env("movingai_room32"), *load_env("static8")]
    result = train(cfg, tmp_path / "run")
    per = result["per_scenario"]
    assert [s["scenario"] for s in per] == [s.name for s in members]  # sizes 5x16 to 32x32
    assert all(s["episodes"] >= 2 for s in per)  # the episodes cover every world


@pytest.fixture(scope="module")
def generated_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("gen") / "run"
    cfg = compose_config(
        ["env=generated", "env.num_maps=8", "agent.episodes=400", "num_envs=32"]
        + ["eval_episodes=8", *FAST]
    )
    train(cfg, run)
    return run


def test_evaluate_on_other_worlds_writes_beside_the_run(generated_run, capsys):
    own = (generated_run / "eval.json").read_text()
    assert evaluate_cli.main([str(generated_run), "--episodes", "8", "env=dynamic35"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("success ") and "eval-dynamic35.json" in out
    other = json.loads((generated_run / "eval-dynamic35.json").read_text())
    assert other["env"] == "dynamic35" and other["trained_on"] == "generated"
    assert other["eval_episodes"] == 8 and len(other["steps_per_episode"]) == 8
    assert (generated_run / "eval.json").read_text() == own  # never over the run's own
    rc = evaluate_cli.main(
        [str(generated_run), "--episodes", "4", "env=movingai",
         "env.map=hybridq/maps/movingai/arena.map", "env.scen=hybridq/maps/movingai/arena.map.scen",
         "env.scen_lines=[7]", "env.movers=[{cell: [20, 20], axis: h, direction: 1}]"]
    )  # fmt: skip
    assert rc == 0 and (generated_run / "eval-movingai-arena.json").is_file()


def test_evaluate_refuses_tables_bound_to_their_map(generated_run, tmp_path, capsys):
    q_run = tmp_path / "q"
    train(compose_config(["env=static8", "agent=q", "agent.episodes=50", "num_envs=8", *FAST]),
          q_run)  # fmt: skip
    capsys.readouterr()
    assert evaluate_cli.main([str(q_run), "env=dynamic35"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "`position` feature" in err and err.count("\n") == 1
    assert not (q_run / "eval-dynamic35.json").exists()
    assert evaluate_cli.main([str(generated_run), "seed=3"]) == 2  # not an env override
    assert "only env overrides" in capsys.readouterr().err
    assert evaluate_cli.main([str(generated_run), "env=nowhere"]) == 2  # Hydra's error, one line
    err = capsys.readouterr().err
    assert err.startswith("error: Could not find 'env/nowhere' (available env options: ")
    assert err.count("\n") == 1 and "search path" not in err


def test_transfer_command_table(tmp_path, capsys):
    from hybridq import transfer

    out = tmp_path / "t"
    rc = transfer.main(
        ["--targets", "dynamic5x16,movingai_empty8", "--out", str(out), "agent.episodes=200"]
        + ["num_envs=16", "env.num_maps=4", "eval_episodes=8", "eval_every=0"]
    )
    assert rc == 0
    md = (out / "transfer.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| dynamic5x16") or
            line.startswith("| movingai_empty8")]  # fmt: skip
    assert len(rows) == 2 and all(row.count("%") == 6 for row in rows)
    own = json.loads((out / "dynamic5x16" / "seed0" / "eval.json").read_text())
    assert f"{own['success_rate']:.1%}" in rows[0]  # the map's own run, from its eval.json
    with (out / "transfer.csv").open() as f:
        assert len(f.read().splitlines()) == 3
    capsys.readouterr()
    # a wrong target is refused before the (default: minutes-long) training on generated worlds
    assert transfer.main(["--targets", "dynamic35,nowhere", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert "Could not find 'env/nowhere' (available env options: corridor20," in err
    assert not (tmp_path / "x").exists()
