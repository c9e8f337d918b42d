# Code deps (lap/..., pipelines/...) are each stage's import closure, written by `python -m tests.helpers.deps --write`
# and checked by tests/unit/test_stage_deps.py: edit the code, rerun --write, never hand-trim the lists.
stages:
  fetch:
    cmd: python -m pipelines.fetch --params params.yaml
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/errors.py
      - lap/data/fetch.py
      - lap/data/readers/__init__.py
      - lap/data/readers/jsonfile.py
      - lap/data/readers/lerobot.py
      - lap/data/readers/lerobot_format.py
      - lap/data/readers/raw.py
      - lap/data/readers/rlds.py
      - lap/data/readers/sources.py
      - lap/data/readers/tfexample.py
      - lap/data/table.py
      - lap/data/video.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model/__init__.py
      - lap/model/config.py
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/fetch.py
    params:
      - fetch
    outs:
      - outputs/fetch/manifest.json:
          cache: false
      - data/raw:                 # the mirrored sources; kept between runs (transfers resume), not cached
          cache: false
          persist: true
    metrics:                      # what the run did (seconds, bytes transferred), outside the manifest
      - outputs/fetch_metrics.json:
          cache: false
  stats:
    cmd: python -m pipelines.stats --params params.yaml
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/errors.py
      - lap/data/readers
      - lap/data/rows.py
      - lap/data/shards/__init__.py
      - lap/data/shards/blocks.py
      - lap/data/shards/samples.py
      - lap/data/shards/stats.py
      - lap/data/table.py
      - lap/data/video.py
      - lap/files.py
      - lap/hashing.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model/__init__.py
      - lap/model/config.py
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/tasks.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/stats.py
      - data/sim                  # the default mixture's data; not data/raw, where your datasets land, but
      - outputs/fetch/manifest.json   # what fetch mirrored there (full-oxe): after fetch, and when it brings more
    params:                       # the keys the pre-training mixture reads, not all of `data`: an entry or a
      - data.mixture              # mixture added for fine-tuning reruns nothing here (docs/your-data.md, 6);
      - data.mixtures.${data.mixture}   # a data.entries entry it names: write it inline (docs/your-data.md)
      - data.balance_weights
      - data.action_horizon
      - data.held_out_embodiments
      - data.val_fraction
      - data.val_episodes
      - data.split_seed
      - data.block_episodes
      - data.max_skip_fraction
      - data.skip_invalid
      - data.success_only
      - stats
      - language_action           # its convention decides the chunks the statistics are taken over
    outs:
      - outputs/stats
    metrics:                      # the wall time, outside the output: unchanged statistics keep their hash
      - outputs/stats_metrics.json:
          cache: false
  shards:
    cmd: python -m pipelines.shards --params params.yaml
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/errors.py
      - lap/data/readers
      - lap/data/rows.py
      - lap/data/shard_files.py
      - lap/data/shards
      - lap/data/table.py
      - lap/data/video.py
      - lap/files.py
      - lap/hashing.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model/__init__.py
      - lap/model/config.py
      - lap/model/tokenizer.py
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/tasks.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/shards.py
      - outputs/stats
      - data/sim                  # as stats: not data/raw, but what fetch mirrored there
      - outputs/fetch/manifest.json
    params:                       # as stats: the pre-training mixture's keys only
      - data.mixture
      - data.mixtures.${data.mixture}
      - data.balance_weights
      - data.action_horizon
      - data.held_out_embodiments
      - data.val_fraction
      - data.val_episodes
      - data.split_seed
      - data.block_episodes
      - data.max_skip_fraction
      - data.skip_invalid
      - data.success_only
      - shards
      - language_action
    outs:
      - outputs/shards
    metrics:                      # the wall time, outside the output: an unchanged shard set keeps its hash
      - outputs/shards_metrics.json:
          cache: false
  sim:
    cmd: python -m pipelines.sim --params params.yaml
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/errors.py
      - lap/data/readers/__init__.py
      - lap/data/readers/jsonfile.py
      - lap/data/readers/lerobot.py
      - lap/data/readers/lerobot_format.py
      - lap/data/readers/variety.py
      - lap/data/table.py
      - lap/data/video.py
      - lap/data/writers/__init__.py
      - lap/data/writers/lerobot.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model/__init__.py
      - lap/model/config.py
      - lap/sections.py
      - lap/sim
      - lap/tasks.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/sim.py
    params:
      - sim
    outs:
      - data/sim
    metrics:                      # wall and CPU seconds, outside the output: the same recording keeps its hash
      - data/sim_metrics.json:
          cache: false
  pretrain:
    matrix:
      method: ${pretrain.methods}
    cmd: python -m pipelines.pretrain --params params.yaml --method ${item.method}
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/augment.py
      - lap/data/collate.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/loader.py
      - lap/data/rows.py
      - lap/data/shard_files.py
      - lap/data/table.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/tasks.py
      - lap/tracking.py
      - lap/train
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/pretrain.py
      - outputs/shards
      - ${vlm_pretrain.pretrain_dep}   # the vlm profile: its VLM checkpoint (default: lap/model, listed above)
    params:
      - pretrain
      - model
      - loader
      - language_action
    outs:
      - outputs/pretrain/${item.method}-${model.preset}.json:
          cache: false
    metrics:
      - outputs/pretrain/metrics/${item.method}-${model.preset}.json:
          cache: false
  pretrain_seeds:               # more training seeds of a method (pretrain_seeds.runs: <method>-seed<N>; none by default)
    matrix:
      run: ${pretrain_seeds.runs}
    cmd: python -m pipelines.pretrain --params params.yaml --method ${item.run}
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/augment.py
      - lap/data/collate.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/loader.py
      - lap/data/rows.py
      - lap/data/shard_files.py
      - lap/data/table.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/tasks.py
      - lap/tracking.py
      - lap/train
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/pretrain.py
      - outputs/shards
      - ${vlm_pretrain.pretrain_dep}   # the vlm profile: its VLM checkpoint (default: lap/model, listed above)
    params:
      - pretrain
      - model
      - loader
      - language_action
    outs:
      - outputs/pretrain/${item.run}-${model.preset}.json:
          cache: false
    metrics:
      - outputs/pretrain/metrics/${item.run}-${model.preset}.json:
          cache: false
  vlm_pretrain:                 # the VLM pre-trained on the simulator's questions (vlm_pretrain.runs: seed<N>; none by default)
    matrix:
      run: ${vlm_pretrain.runs}
    cmd: python -m pipelines.vlm_pretrain --params params.yaml --run ${item.run}
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/table.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/sim/vl_corpus.py
      - lap/tracking.py
      - lap/train/__init__.py
      - lap/train/job.py
      - lap/train/vlm_pretrain.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/vlm_pretrain.py
      - outputs/shards            # its tokenizer (tokenizers/text), the methods' own
    params:
      - vlm_pretrain
      - model
    outs:
      - ${vlm_pretrain.out_dir}/${item.run}
    metrics:
      - ${vlm_pretrain.out_dir}/metrics/${item.run}.json:
          cache: false
  pretrain_scaling:
    matrix:
      preset: ${pretrain.scaling_presets}
    cmd: >-
      python -m pipelines.pretrain --params params.yaml --method ${pretrain.scaling_method}
      --preset ${item.preset} --scaling
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/augment.py
      - lap/data/collate.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/loader.py
      - lap/data/rows.py
      - lap/data/shard_files.py
      - lap/data/table.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/tasks.py
      - lap/tracking.py
      - lap/train
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/pretrain.py
      - outputs/shards
      - ${vlm_pretrain.pretrain_dep}   # the vlm profile: its VLM checkpoint (default: lap/model, listed above)
    params:
      - pretrain
      - model
      - loader
      - language_action
    outs:
      - outputs/pretrain/${pretrain.scaling_method}-${item.preset}.json:
          cache: false
    metrics:
      - outputs/pretrain/metrics/${pretrain.scaling_method}-${item.preset}.json:
          cache: false
  finetune:
    matrix:
      method: ${finetune.methods}
      episodes: ${finetune.num_episodes}
    cmd: >-
      python -m pipelines.finetune --params params.yaml --method ${item.method} --episodes ${item.episodes}
      --out outputs/finetune/${item.method}-${model.preset}-${finetune.target_embodiment}-${item.episodes}.json
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data
      - lap/files.py
      - lap/hashing.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/sim/__init__.py
      - lap/sim/config.py
      - lap/sim/embodiments.py
      - lap/sim/tasks.py
      - lap/tasks.py
      - lap/tracking.py
      - lap/train
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/finetune.py
      - outputs/shards
      - outputs/pretrain/${item.method}-${model.preset}.json
      - data/raw                  # your datasets (finetune.mixture), fetched or copied there
    params:
      - finetune
      - data                      # data.entries and data.mixtures (finetune.mixture)
      - loader
      - language_action
    outs:
      - outputs/finetune/${item.method}-${model.preset}-${finetune.target_embodiment}-${item.episodes}.json:
          cache: false
    metrics:
      - outputs/finetune/metrics/${item.method}-${model.preset}-${finetune.target_embodiment}-${item.episodes}.json:
          cache: false
  evaluate:
    cmd: python -m pipelines.evaluate --params params.yaml
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/collate.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/errors.py
      - lap/data/rows.py
      - lap/data/shard_files.py
      - lap/data/table.py
      - lap/data/video.py
      - lap/eval
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/serve
      - lap/sim
      - lap/tasks.py
      - lap/tracking.py
      - lap/train/__init__.py
      - lap/train/checkpoint.py
      - lap/train/job.py
      - lap/train/optim.py
      - lap/train/parallel.py
      - lap/train/session.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/evaluate.py
      - outputs/shards
      - outputs/pretrain
      - outputs/finetune
      - data/sim                  # the demonstrations' seeds, which the trial seeds must avoid
    params:
      - evaluate
    outs:
      - outputs/evaluate/manifest.json:
          cache: false
      - outputs/evaluate/methods:
          cache: false
      - outputs/evaluate/analyses.json:
          cache: false
      - outputs/evaluate/videos:
          cache: false
      - outputs/evaluate/plots:
          cache: false
    metrics:
      - outputs/evaluate/metrics.json:
          cache: false
  report:
    cmd: python -m pipelines.report --params params.yaml
    deps:
      - lap/__init__.py
      - lap/config.py
      - lap/data/__init__.py
      - lap/data/collate.py
      - lap/data/config.py
      - lap/data/conventions.py
      - lap/data/entries.yaml
      - lap/data/entry.py
      - lap/data/errors.py
      - lap/data/rows.py
      - lap/data/shard_files.py
      - lap/data/table.py
      - lap/data/video.py
      - lap/eval/__init__.py
      - lap/eval/closed_loop.py
      - lap/eval/intervals.py
      - lap/eval/metrics.py
      - lap/eval/offline.py
      - lap/eval/page.py
      - lap/eval/paired.py
      - lap/eval/plots.py
      - lap/eval/report.py
      - lap/files.py
      - lap/language_action
      - lap/logs.py
      - lap/methods
      - lap/model
      - lap/sections.py
      - lap/serve
      - lap/sim
      - lap/tasks.py
      - lap/tracking.py
      - lap/train/__init__.py
      - lap/train/checkpoint.py
      - lap/train/job.py
      - lap/train/optim.py
      - lap/train/parallel.py
      - lap/types.py
      - pipelines/__init__.py
      - pipelines/_stage.py
      - pipelines/report.py
      - outputs/evaluate/manifest.json
    params:
      - report
    outs:
      - outputs/report:
          cache: false
plots:                          # one line per method file (evaluate writes a file for every evaluate.methods entry)
  - data_efficiency:
      template: linear
      x: x
      y:
        outputs/evaluate/plots/data_efficiency/lap.csv: success_rate
        outputs/evaluate/plots/data_efficiency/pi05_fast.csv: success_rate
        outputs/evaluate/plots/data_efficiency/pi0.csv: success_rate
      title: "Data efficiency: closed-loop success vs demonstrations"
      x_label: demonstrations
      y_label: success rate
  - compute_efficiency:
      template: linear
      x: x
      y:
        outputs/evaluate/plots/compute_efficiency/lap.csv: success_rate
        outputs/evaluate/plots/compute_efficiency/pi05_fast.csv: success_rate
        outputs/evaluate/plots/compute_efficiency/pi0.csv: success_rate
      title: "Compute efficiency: closed-loop success vs fine-tuning steps"
      x_label: fine-tuning steps
      y_label: success rate
  - scaling_token_loss:
      template: linear
      x: num_parameters
      y:
        outputs/evaluate/plots/scaling/lap.csv: token_loss_drop_pct
        outputs/evaluate/plots/scaling/pi05_fast.csv: token_loss_drop_pct
        outputs/evaluate/plots/scaling/pi0.csv: token_loss_drop_pct
      title: "Scaling: token validation loss, % drop vs the smallest model"
      x_label: parameters
      y_label: "% drop"
  - scaling_flow_loss:
      template: linear
      x: num_parameters
      y:
        outputs/evaluate/plots/scaling/lap.csv: flow_val_loss
        outputs/evaluate/plots/scaling/pi05_fast.csv: flow_val_loss
        outputs/evaluate/plots/scaling/pi0.csv: flow_val_loss
      title: "Scaling: flow validation loss"
      x_label: parameters
      y_label: flow val loss
  - closed_loop_success:
      template: bar_horizontal
      x: rate
      y:
        outputs/evaluate/plots/closed_loop/lap.csv: group
        outputs/evaluate/plots/closed_loop/pi05_fast.csv: group
        outputs/evaluate/plots/closed_loop/pi0.csv: group
      title: "Closed-loop success per embodiment and task"
      x_label: success rate
      y_label: embodiment/task
