"""Simulator data for the tests: demonstrations recorded by the sim stage's function, with their stats and shards."""

from __future__ import annotations

from lap.config import DataConfig, LanguageActionConfig, Params, ShardsConfig, SimConfig, StatsConfig


def build_sim_shards(
    root,
    *,
    training,
    held_out,
    tasks=("lift",),
    training_episodes=3,
    held_out_episodes=2,
    demo_noise=None,
    executor="local",
    val_fraction=0.025,
):
    """Record simulator demonstrations and build their stats and shards with the stages' own `run`s."""
    from pipelines import shards, sim, stats

    params = Params(
        sim=SimConfig(
            out_dir=str(root / "sim"), training_embodiments=training, held_out_embodiments=held_out, tasks=tasks,
            training_episodes=training_episodes, held_out_episodes=held_out_episodes, executor=executor,
            progress=False, demo_noise=demo_noise or {},
        ),
        data=DataConfig(
            mixture="sim",
            mixtures={"sim": [{"name": "sim", "path": str(root / "sim"), "entry": "sim"}]},
            val_fraction=val_fraction,
            val_episodes=0,  # the hash fraction only: params.yaml's 5 per arm would take every one of these few
        ),
        stats=StatsConfig(out_dir=str(root / "stats"), executor="local", progress=False),
        shards=ShardsConfig(
            out_dir=str(root / "shards"), stats_dir=str(root / "stats"), executor="local", progress=False
        ),
        language_action=LanguageActionConfig(),
    )  # fmt: skip
    sim.run(params)
    stats.run(params)
    shards.run(params)
    return root / "shards", root / "sim"
