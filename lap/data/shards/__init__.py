"""Building the language-action shards from the readers' Episodes: work blocks and splits, the mixture,
normalization statistics, samples (chunks, texts, prompts, views), the shard build with its accounting,
tokenizers and report, and the fine-tuning shards. Training, evaluation and serving never import this package:
they read shards through lap.data.loader and lap.data.rows."""
